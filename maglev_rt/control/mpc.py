"""Condensed linear MPC of the paper's section 3, with integral action (eqs. 6-17).

Everything is built once in :class:`MpcController.__init__`; :meth:`MpcController.step`
then only writes preallocated vectors in place and calls the QP.

Formulation (exactly the paper's, in deviations from ``(y_bar, u_bar)``)
-----------------------------------------------------------------------
- Augmented state ``xi = [x; u[k-1]]``, ``A = [[Ad, Bd], [0, 1]]``, ``B = [Bd; 1]``,
  ``C = [Cd, 0]`` (eqs. 8-10); prediction ``Yhat = P dU + Q xi`` (eq. 11) with
  ``P[i, j] = C A^(i-j) B`` for ``i >= j`` and no moves after the control horizon.
- Cost ``(R - Yhat)'(R - Yhat) + rho dU'dU`` (eq. 12); as a QP
  ``1/2 dU' H dU + f' dU`` with ``H = P'P + rho I`` and ``f = P'(Q xi - R)``
  (eq. 12 times 1/2: the same minimiser).
- Integral action (eqs. 14-17, when ``eta > 0``): ``xi_a = [xi; z]``,
  ``A_a = [[A, 0], [-C, 1]]``, ``B_a = [B; 0]``, ``H = [0; 1]``, ``C_a = [[C, 0], [0, eta]]``,
  ``Yhat_a = P_a dU + Q_a xi_a + V R`` and ``R_a = [r, 0, r, 0, ...]``. ``z`` is kept here:
  ``z[k+1] = z[k] + r[k] - y[k]``, applied by :meth:`MpcController.integrate`, which the
  caller calls only when the integration is allowed (the loop's anti-windup rule:
  conditional integration, README "Anti-windup").
- Constraints (eq. 13): ``du_min <= du <= du_max`` (box), ``u_min <= u[k-1] + T_M dU <= u_max``
  (M rows) and ``y_min <= P dU + Q xi <= y_max`` (N rows), the last hard (as the paper) or
  soft: one slack ``s >= 0`` shared by all output rows, ``y_min - s <= yhat <= y_max + s``,
  with the exact (L1) penalty ``slack_weight * s`` plus ``1e-2 s^2 / 2`` for strict convexity,
  so the QP is always feasible and ``s = 0`` whenever the hard problem is feasible (for a
  large enough weight).

Conditioning (``MpcSettings.prediction``)
----------------------------------------
By default the QP's variables are those of :func:`conditioned_prediction` (the same optimum,
a Hessian well-conditioned at any horizon); ``plan_v`` is always the moves.

The module is one piece (over 450 lines) because the conditioned and the plain prediction
feed the same QP rows, bounds and moves: they are one formulation in two sets of variables.

Where the paper is silent (README): the reference is held over the horizon (``R = r[k] 1``,
"Reference over the horizon"); an estimated input disturbance ``d`` enters as
``xi[2] = u[k-1] - u_bar + d``, the input constraints staying on the real ``u``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from maglev_rt.control.plant import LinearModel
from maglev_rt.control.qp import FAILED, SOLVED, QpData, QpSolver

FloatArray = NDArray[np.float64]

_SLACK_QUADRATIC = 1e-2  # V^-2; strict convexity, negligible beside the L1 weight


@dataclass(frozen=True)
class MpcSettings:
    """Tuning and limits: ``[controller]`` and the rig's limits
    (:func:`maglev_rt.runtime.session.mpc_settings`), checked there by the schema.

    Attributes
    ----------
    prediction_horizon : N, samples.
    control_horizon : M, samples, ``1 <= M <= N``.
    rho : weight of the control moves (eq. 6), > 0.
    eta : weight of the integral state (eq. 16); ``0`` disables integral action.
    du_max_v : largest move per sample in V (``None``: no rate constraint); the
        constraint is symmetric, ``-du_max_v <= du <= du_max_v``.
    u_min_v, u_max_v : input limits in V (both ``None``: no input constraint).
    y_min_v, y_max_v : predicted-output limits in V (used unless ``output_constraint='off'``).
    output_constraint : ``"soft"``, ``"hard"`` or ``"off"``.
    slack_weight : exact-penalty weight of the output slack, per V.
    prediction : ``"conditioned"`` (the QP in the variables of
        :func:`conditioned_prediction`, same optimum, well-conditioned at any horizon) or
        ``"plain"`` (the moves ``dU`` themselves, eq. 11 as printed).
    """

    prediction_horizon: int
    control_horizon: int
    rho: float
    eta: float
    du_max_v: float | None
    u_min_v: float | None
    u_max_v: float | None
    y_min_v: float
    y_max_v: float
    output_constraint: str
    slack_weight: float
    prediction: str

    def validate(self) -> None:
        """Raise ``ValueError`` on the settings the matrices cannot be built from (the
        schema and its rules check the rest): horizons outside ``1 <= M <= N``, one input
        limit without the other."""
        if not 1 <= self.control_horizon <= self.prediction_horizon:
            raise ValueError(f"MPC settings: control_horizon={self.control_horizon} must be in"
                             f" [1, prediction_horizon={self.prediction_horizon}]")
        if (self.u_min_v is None) != (self.u_max_v is None):
            raise ValueError("MPC settings: u_min_v and u_max_v must both be set or both None")


def augmented_model(model: LinearModel, eta: float) -> tuple[FloatArray, FloatArray,
                                                             FloatArray, FloatArray]:
    """The prediction model's matrices ``(A, B, C, H)`` (eqs. 9-10, or 15-16 if ``eta > 0``).

    Returns
    -------
    a : (3, 3) or (4, 4); b : (3, 1) or (4, 1); c : (1, 3) or (2, 4);
    h : (3, 1) zeros or (4, 1) ``[0, 0, 0, 1]`` (the reference input of eq. 15).
    """
    ad, bd, cd = model.ad, model.bd, model.cd
    a = np.block([[ad, bd], [np.zeros((1, 2)), np.ones((1, 1))]])
    b = np.vstack([bd, [[1.0]]])
    c = np.hstack([cd, [[0.0]]])
    if eta <= 0.0:
        return a, b, c, np.zeros((3, 1))
    a_a = np.block([[a, np.zeros((3, 1))], [-c, np.ones((1, 1))]])
    b_a = np.vstack([b, [[0.0]]])
    c_a = np.block([[c, np.zeros((1, 1))], [np.zeros((1, 3)), np.array([[eta]])]])
    h = np.array([[0.0], [0.0], [0.0], [1.0]])
    return a_a, b_a, c_a, h


def condensed(a: FloatArray, b: FloatArray, c: FloatArray, n_pred: int,
              n_ctrl: int) -> tuple[FloatArray, FloatArray]:
    """Prediction matrices ``P`` and ``Q`` of eq. (11).

    Parameters
    ----------
    a : (nx, nx); b : (nx, nu); c : (ny, nx); n_pred : N; n_ctrl : number of input columns.

    Returns
    -------
    p : (N*ny, n_ctrl*nu), block ``(i, j) = C A^(i-j) B`` for ``i >= j``, zero above.
    q : (N*ny, nx), block ``i = C A^(i+1)`` (``i`` from 0).
    """
    nx, nu = b.shape
    ny = c.shape[0]
    markov = [c @ b]  # C A^k B for k = 0 .. N-1
    apow = np.eye(nx)
    q = np.zeros((n_pred * ny, nx))
    for i in range(n_pred):
        apow = apow @ a
        q[i * ny:(i + 1) * ny] = c @ apow
        if i + 1 < n_pred:
            markov.append(c @ apow @ b)
    p = np.zeros((n_pred * ny, n_ctrl * nu))
    for i in range(n_pred):
        for j in range(min(i + 1, n_ctrl)):
            p[i * ny:(i + 1) * ny, j * nu:(j + 1) * nu] = markov[i - j]
    return p, q


@dataclass(frozen=True)
class Conditioned:
    """The prediction in the conditioned variables ``v`` (see :func:`conditioned_prediction`).

    Attributes
    ----------
    p : (N*ny, M) and q : (N*ny, nx): ``Yhat = p v + q xi`` (the rows of eq. 11's ``P``, ``Q``).
    lv : (M, M) and lx : (M, nx): the moves, ``dU = lv v + lx xi``.
    lam : the unstable eigenvalue; scale : ``omega = scale * w_M``.
    """

    p: FloatArray
    q: FloatArray
    lv: FloatArray
    lx: FloatArray
    lam: float
    scale: float


def conditioned_prediction(a: FloatArray, b: FloatArray, c: FloatArray, n_pred: int,
                           n_ctrl: int) -> Conditioned | None:
    """The condensed prediction in variables that keep its Hessian well-conditioned.

    Why, and the condition numbers: README, "Long horizons: the QP is conditioned, not the
    cost". The ill-conditioned direction is the unstable mode's amplitude ``w_M = f' xi_M``
    at the end of the control horizon (``f`` its left eigenvector, ``e`` the right one), so
    the variables are ``v = [du_0, ..., du_(M-2), omega]`` with ``omega = scale * w_M``,
    ``scale = lam^(N-M) |C e| sqrt(sum_j lam^-2j)`` (``omega``'s column has norm ~1), and
    ``du_(M-1)`` follows from ``w_M`` (``f'B != 0``). The tail is propagated on the stable
    part ``A_s = A - lam e f'`` plus ``lam^(k-M) e w_M`` exactly, so no entry grows.

    Parameters
    ----------
    a : (nx, nx); b : (nx, 1); c : (ny, nx); n_pred : N; n_ctrl : M.

    Returns
    -------
    The matrices, or ``None`` when there is nothing to condition or the construction does
    not apply (no unstable eigenvalue, more than one, a complex one, or ``f'B = 0``): the
    caller then uses the plain prediction.
    """
    nx = a.shape[0]
    ev, right = np.linalg.eig(a)
    unstable = np.flatnonzero(np.abs(ev) > 1.0 + 1e-9)
    if unstable.size != 1 or abs(ev[unstable[0]].imag) > 0.0 or b.shape[1] != 1:
        return None
    lam = float(ev[unstable[0]].real)
    e = np.real(right[:, unstable[0]])
    evl, left = np.linalg.eig(a.T)
    f = np.real(left[:, int(np.argmin(np.abs(evl - lam)))])
    f = f / float(f @ e)
    beta = float(f @ b[:, 0])
    if not abs(beta) > 1e-12 * float(np.linalg.norm(f) * np.linalg.norm(b)):
        return None
    m, tail = n_ctrl, n_pred - n_ctrl
    gain = float(np.linalg.norm(c @ e)) * float(np.sqrt(np.sum(lam ** (-2.0 * np.arange(tail)))))
    scale = lam ** tail * (gain if gain > 0.0 else 1.0)
    # du_(M-1) = (omega / scale - lam^M f' xi - sum_(i<M-1) lam^(M-1-i) beta du_i) / beta
    lv = np.eye(m)
    lx = np.zeros((m, nx))
    lv[m - 1, :m - 1] = -lam ** np.arange(m - 1, 0, -1, dtype=float)
    lv[m - 1, m - 1] = 1.0 / (scale * beta)
    lx[m - 1] = -(lam ** m) * f / beta
    ny = c.shape[0]
    p = np.zeros((n_pred * ny, m))
    q = np.zeros((n_pred * ny, nx))
    sx, sv = np.eye(nx), np.zeros((nx, m))  # xi_k = sx xi + sv v
    a_s = a - lam * np.outer(e, f)
    ce = c @ e
    apow = np.eye(nx)
    for k in range(1, n_pred + 1):
        rows = slice((k - 1) * ny, k * ny)
        if k <= m:
            sx = a @ sx + b @ lx[k - 1:k]
            sv = a @ sv + b @ lv[k - 1:k]
            q[rows], p[rows] = c @ sx, c @ sv
        else:  # xi_k = A_s^(k-M) xi_M + lam^(k-M) e w_M, w_M = omega / scale
            apow = a_s @ apow
            q[rows] = c @ apow @ sx
            p[rows] = c @ apow @ sv
            p[rows, m - 1] += lam ** (k - m) / scale * ce
    return Conditioned(p, q, lv, lx, lam, scale)


class MpcController:
    """The paper's constrained MPC, one ``step`` per sample, on preallocated buffers.

    A steady-state ``step`` allocates no buffer and retains nothing (but the QP warm start's
    factor cache, when it meets an active set for the first time); numpy's call machinery
    (views, 0-d results, the QP's call) allocates and frees a little within it (a whole
    cycle's, measured with tracemalloc, is in section 5 of ``BENCHMARKS.md``).

    Parameters
    ----------
    model : prediction model (deviations from ``model.y_bar_v``, ``model.u_bar_v``).
    settings : horizons, weights, limits.
    solver : a :class:`~maglev_rt.control.qp.QpSolver` (set up here), or ``None`` for the
        unconstrained closed form ``dU* = (P'P + rho I)^-1 P'(R - Q xi)`` (all
        constraints ignored; the actuator limits downstream still act).

    Attributes after each :meth:`step`
    ----------------------------------
    du_v : first move, V. ``u_cmd_v`` : ``u[k-1] + du``, V.
    candidate_v : (M,) this step's optimal moves (valid when ``status`` is SOLVED).
    plan_v : (M,) the *committed* plan: the last optimal moves that were applied
        (:meth:`commit`); :meth:`fallback_du` shifts it. ``slack_v`` : output slack, V
        (0 if hard/off).
    status : QP status (``qp.SOLVED`` on success).

    A step's answer becomes the plan only when the caller applies it (:meth:`commit`): a
    solve that is late, or otherwise not applied, leaves the previous plan in place for
    :meth:`fallback_du`. The integral state moves only on :meth:`integrate`.
    """

    def __init__(self, model: LinearModel, settings: MpcSettings, solver: QpSolver | None) -> None:
        settings.validate()
        self.model = model
        self.settings = settings
        n_pred, n_ctrl = settings.prediction_horizon, settings.control_horizon
        self.integral = settings.eta > 0.0
        a, b, c, h = augmented_model(model, settings.eta)
        p_a, q_a = condensed(a, b, c, n_pred, n_ctrl)
        ny = c.shape[0]
        if self.integral:
            v, _ = condensed(a, h, c, n_pred, n_pred)
            r_target = np.tile([1.0, 0.0], n_pred)  # R_a = [r, 0, r, 0, ...]
            r_gain = r_target - v @ np.ones(n_pred)
        else:
            v = np.zeros((n_pred, n_pred))
            r_gain = np.ones(n_pred)
        self.p_a, self.q_a, self.v = p_a, q_a, v
        # the QP's variables: dU itself (plain) or v with dU = l v + lx xi (conditioned)
        self.conditioned = (conditioned_prediction(a, b, c, n_pred, n_ctrl)
                            if settings.prediction == "conditioned" else None)
        cp = self.conditioned
        if cp is None:
            p_v, q_v = p_a, q_a
            self._l, self._lx = np.eye(n_ctrl), np.zeros((n_ctrl, a.shape[0]))
        else:
            p_v, q_v = cp.p, cp.q
            self._l, self._lx = cp.lv, cp.lx
        self.p_y, self.q_y = p_v[::ny], q_v[::ny]  # rows of y predictions
        hess = p_v.T @ p_v + settings.rho * self._l.T @ self._l
        self.f_xi = p_v.T @ q_v + settings.rho * self._l.T @ self._lx  # f = f_xi xi + f_r r_dev
        self.f_r = -p_v.T @ r_gain
        self._vbuf = np.zeros(n_ctrl)
        # z = [v; din], din = [xi; r - y_bar; u[k-1]; 1]: the QP's vectors are linear in din
        # (_affine_program) and the moves in [v; xi] (_moves): one product each per step
        nx = a.shape[0]
        self._z = np.zeros(n_ctrl + nx + 3)
        self._z[-1] = 1.0
        self._zv = self._z[:n_ctrl]
        self._din = self._z[n_ctrl:]
        self._xi = self._din[:nx]
        self._z_moves = self._z[:n_ctrl + nx]  # [v; xi]: dU = [l, lx] [v; xi]
        self._w_moves = np.hstack([self._l, self._lx])
        self._fdu = np.zeros(n_ctrl)
        self._fr = np.zeros(n_ctrl)
        self._qy = np.zeros(n_pred)
        self.plan_v = np.zeros(n_ctrl)
        self.candidate_v = np.zeros(n_ctrl)
        self._plan_pos = n_ctrl  # no valid plan yet
        self.z = 0.0
        self._err_v = 0.0  # r - y of the last step, for integrate()
        self.du_v = 0.0
        self.u_cmd_v = 0.0
        self.slack_v = 0.0
        self.status = SOLVED
        self.solver = solver
        try:  # H^-1, for the closed form
            self.k_unc = np.linalg.solve(hess, np.eye(n_ctrl))
        except np.linalg.LinAlgError:  # the plain formulation's doubles at N >~ 150
            self.k_unc = np.linalg.pinv(hess)
        # the closed form's first move, du_0 = w xi + wr (r - y_bar), as floats (take_over)
        gain0 = self._l[0] @ self.k_unc
        self._du0_w = tuple(float(x) for x in self._lx[0] - gain0 @ self.f_xi)
        self._du0_r = -float(gain0 @ self.f_r)
        self.soft = settings.output_constraint == "soft"
        self._fused = False  # _build_qp: the solver fills the QP and the moves itself
        self._solve_state: Callable[..., int] = lambda *state: FAILED
        self._y_bar_v, self._u_bar_v = float(model.y_bar_v), float(model.u_bar_v)
        self._use_u = settings.u_min_v is not None
        self._use_y = settings.output_constraint != "off"
        if solver is not None:
            self._build_qp(hess, solver)

    # ------------------------------------------------------------------ setup
    def _build_qp(self, hess: FloatArray, solver: QpSolver) -> None:
        s = self.settings
        n_pred, n_ctrl = s.prediction_horizon, s.control_horizon
        n = n_ctrl + (1 if self.soft else 0)
        h = np.zeros((n, n))
        h[:n_ctrl, :n_ctrl] = hess
        blocks = []
        cp = self.conditioned
        # conditioned: the last move is no variable; its rate limit is a row, and the input
        # rows act on l v (+ lx xi, moved into their bounds each step)
        self._du_row = cp is not None and s.du_max_v is not None
        offsets = []
        lo_base, hi_base = [], []
        if self._du_row:
            assert s.du_max_v is not None
            blocks.append(np.hstack([self._l[-1:], np.zeros((1, n - n_ctrl))]))
            offsets.append(self._lx[-1:])
            lo_base.append(-s.du_max_v)
            hi_base.append(s.du_max_v)
        if self._use_u:
            tri = np.tril(np.ones((n_ctrl, n_ctrl)))
            blocks.append(np.hstack([tri @ self._l, np.zeros((n_ctrl, n - n_ctrl))]))
            offsets.append(tri @ self._lx)
            lo_base += [0.0] * n_ctrl
            hi_base += [0.0] * n_ctrl
        if self._use_y:
            if self.soft:
                h[n_ctrl, n_ctrl] = _SLACK_QUADRATIC
                ones = np.ones((n_pred, 1))
                blocks += [np.hstack([self.p_y, ones]), np.hstack([self.p_y, -ones])]
            else:
                blocks.append(self.p_y)
        g = np.vstack(blocks) if blocks else np.zeros((0, n))
        du = np.inf if s.du_max_v is None else s.du_max_v
        xl = np.full(n, -du)
        xu = np.full(n, du)
        if cp is not None:
            xl[n_ctrl - 1], xu[n_ctrl - 1] = -np.inf, np.inf  # omega
        if self.soft:
            xl[n_ctrl], xu[n_ctrl] = 0.0, np.inf
        self.qp = QpData(h, g, xl, xu)
        d = self.qp
        self._vec = d.vec  # [f; lo; hi]: one product fills all three (_fill_qp)
        if self.soft:
            d.f[n_ctrl] = s.slack_weight
        # views into the per-step vectors, made once
        self._f_du = d.f[:n_ctrl]
        row = 1 if self._du_row else 0
        n_off = row + (n_ctrl if self._use_u else 0)
        self._shift = cp is not None and n_off > 0
        if self._shift:
            self._off = np.vstack(offsets)
            self._offv = np.zeros(n_off)
            self._lo_base, self._hi_base = np.array(lo_base), np.array(hi_base)
            self._lo_c, self._hi_c = d.lo[:n_off], d.hi[:n_off]
        if self._use_u:
            self._lo_u, self._hi_u = d.lo[row:row + n_ctrl], d.hi[row:row + n_ctrl]
            row += n_ctrl
        if self._use_y:
            self._lo_y = d.lo[row:row + n_pred]
            if self.soft:  # [P 1] dU >= y_min - Q xi ; [P -1] dU <= y_max - Q xi
                self._hi_y = d.hi[row + n_pred:row + 2 * n_pred]
                d.hi[row:row + n_pred] = np.inf
                d.lo[row + n_pred:row + 2 * n_pred] = -np.inf
            else:
                self._hi_y = d.hi[row:row + n_pred]
        self._y_min_dev = s.y_min_v - self.model.y_bar_v
        self._y_max_dev = s.y_max_v - self.model.y_bar_v
        self._affine_program()
        # piqp zeroes for good a row whose bounds are both infinite at setup: give every
        # row its real bounds (those of the operating point) before setting up.
        self._fill_state(self.model.y_bar_v, 0.0, self.model.u_bar_v, 0.0)
        self._fill_qp(self.model.y_bar_v, self.model.u_bar_v)
        solver.setup(d)
        self._x_moves = solver.x[:self.settings.control_horizon]  # setup made solver.x
        # one compiled call per step where the solver has one: it fills the QP from the
        # state with _prog, solves, checks and writes candidate_v (qp.WarmStartSolver)
        bind = getattr(solver, "bind_program", None)
        self._fused = bind is not None and bind(
            self._prog, self._z, None if cp is None else self._w_moves, self.candidate_v)
        if self._fused:
            self._solve_state = solver.solve_state  # type: ignore[attr-defined]

    def _affine_program(self) -> None:
        """``[f; lo; hi] = prog din`` for ``din = [xi; r - y_bar; u[k-1]; 1]``.

        :meth:`_gradient` and :meth:`_fill_bounds` (eqs. 12-13, step by step: about a dozen
        numpy calls) are affine in ``[xi; r - y_bar; u[k-1]]``; their columns are read off
        once here by evaluating them at ``0`` (the last column, the constant) and at each
        unit vector, so a step fills the QP with one product (:meth:`_fill_qp`). Rows with
        an infinite bound keep it (their other entries are 0) for a finite ``din``; a NaN in
        the state makes every entry NaN (the QP then fails and the deadline monitor falls
        back; the supervisor rejects a non-finite reading before it gets here).
        ``tests/test_mpc.py`` checks the fills agree.
        """
        nx = self._xi.size
        y_bar = self.model.y_bar_v

        def fill(din: FloatArray) -> FloatArray:
            self._din[:nx + 2] = din
            self._gradient(y_bar + din[nx], self._f_du)
            self._fill_bounds(float(din[nx + 1]))
            return self._vec.copy()

        base = fill(np.zeros(nx + 2))
        with np.errstate(invalid="ignore"):  # inf - inf on the rows without a bound
            prog = np.column_stack([*(fill(e) - base for e in np.eye(nx + 2)), base])
        prog[~np.isfinite(base), :-1] = 0.0
        self._prog = prog

    def _fill_qp(self, r_v: float, u_prev_v: float) -> None:
        """The QP's ``f``, ``lo`` and ``hi`` for this step (``xi`` already filled)."""
        nx = self._xi.size
        self._din[nx] = r_v - self.model.y_bar_v
        self._din[nx + 1] = u_prev_v
        np.dot(self._prog, self._din, out=self._vec)

    def reset(self) -> None:
        """Forget the integral state, the plan and the solver's warm start."""
        self.z = 0.0
        self._err_v = 0.0
        self._plan_pos = self.settings.control_horizon
        self.plan_v.fill(0.0)
        self.candidate_v.fill(0.0)
        reset = getattr(self.solver, "reset", None)
        if reset is not None:
            reset()

    # ---------------------------------------------------------------- per step
    def _fill_state(self, y_v: float, ydot_v_per_s: float, u_prev_v: float, d_v: float) -> None:
        xi = self._xi
        xi[0] = y_v - self.model.y_bar_v
        xi[1] = ydot_v_per_s
        xi[2] = u_prev_v - self.model.u_bar_v + d_v
        if self.integral:
            xi[3] = self.z

    def _fill_bounds(self, u_prev_v: float) -> None:
        if self._shift:  # conditioned: [du_(M-1) row; input rows] move by their lx xi
            np.dot(self._off, self._xi, out=self._offv)
            np.subtract(self._lo_base, self._offv, out=self._lo_c)
            np.subtract(self._hi_base, self._offv, out=self._hi_c)
        if self._use_u:
            assert self.settings.u_min_v is not None and self.settings.u_max_v is not None
            if self._shift:
                self._lo_u += self.settings.u_min_v - u_prev_v
                self._hi_u += self.settings.u_max_v - u_prev_v
            else:
                self._lo_u.fill(self.settings.u_min_v - u_prev_v)
                self._hi_u.fill(self.settings.u_max_v - u_prev_v)
        if self._use_y:
            np.dot(self.q_y, self._xi, out=self._qy)
            np.subtract(self._y_min_dev, self._qy, out=self._lo_y)
            np.subtract(self._y_max_dev, self._qy, out=self._hi_y)

    def _moves(self, v: FloatArray) -> None:
        """``candidate_v`` from the QP's first ``M`` variables (``dU = l v + lx xi``, one
        product with ``[v; xi]``, the head of ``z``)."""
        cand = self.candidate_v
        if self.conditioned is None:
            np.copyto(cand, v)
        else:
            np.copyto(self._zv, v)
            np.dot(self._w_moves, self._z_moves, out=cand)

    def _gradient(self, r_v: float, out: FloatArray) -> None:
        np.dot(self.f_xi, self._xi, out=out)
        np.multiply(self.f_r, r_v - self.model.y_bar_v, out=self._fr)
        np.add(out, self._fr, out=out)

    def step(self, y_v: float, ydot_v_per_s: float, u_prev_v: float, r_v: float,
             d_v: float = 0.0) -> int:
        """Compute this sample's move.

        Parameters
        ----------
        y_v : measured (or estimated) sensor voltage, V.
        ydot_v_per_s : estimated rate, V/s.
        u_prev_v : ``u[k-1]``, the input of the previous sample, V.
        r_v : reference, V (held over the horizon).
        d_v : estimated input disturbance, V (0 without one).

        Returns
        -------
        int : the QP status (``qp.SOLVED`` on success). On failure ``du_v`` is 0 and the
        caller (the deadline monitor) decides the fallback with :meth:`fallback_du`. The
        answer is in ``candidate_v``; it becomes the plan on :meth:`commit`.
        """
        solver = self.solver
        cand = self.candidate_v
        if self._fused:  # din = [xi; r - y_bar; u[k-1]; 1] and the rest in one call
            y_bar = self._y_bar_v
            du_v = u_prev_v - self._u_bar_v + d_v
            if self.integral:
                st = self._solve_state(y_v - y_bar, ydot_v_per_s, du_v, self.z, r_v - y_bar,
                                       u_prev_v)
            else:
                st = self._solve_state(y_v - y_bar, ydot_v_per_s, du_v, r_v - y_bar, u_prev_v)
            self.status = st
            if st == SOLVED:
                assert solver is not None
                if not solver.moved:  # the backend's answer: the moves in numpy
                    self._moves(self._x_moves)
                self.slack_v = float(solver.x[-1]) if self.soft else 0.0
                self.du_v = float(cand[0])
            else:
                self.du_v = 0.0
            self.u_cmd_v = u_prev_v + self.du_v
            self._err_v = r_v - y_v
            return st
        self._fill_state(y_v, ydot_v_per_s, u_prev_v, d_v)
        if solver is None:
            self._gradient(r_v, self._fdu)
            np.dot(self.k_unc, self._fdu, out=self._vbuf)
            np.negative(self._vbuf, out=self._vbuf)
            self._moves(self._vbuf)
            self.status = SOLVED
        else:
            self._fill_qp(r_v, u_prev_v)
            self.status = solver.solve()
            if self.status == SOLVED:
                self._moves(self._x_moves)
                self.slack_v = float(solver.x[-1]) if self.soft else 0.0
        self.du_v = float(cand[0]) if self.status == SOLVED else 0.0
        self.u_cmd_v = u_prev_v + self.du_v
        self._err_v = r_v - y_v
        return self.status

    def commit(self) -> None:
        """The step's answer was applied: it becomes the plan :meth:`fallback_du` shifts."""
        np.copyto(self.plan_v, self.candidate_v)
        self._plan_pos = 0

    def integrate(self) -> None:
        """``z += r - y`` of the last :meth:`step` (eq. 14; no-op without integral action)."""
        if self.integral:
            self.z += self._err_v

    def hold_integral(self, y_v: float, ydot_v_per_s: float, u_prev_v: float, r_v: float,
                      d_v: float = 0.0) -> None:
        """Bumpless start with integral action: set ``z`` so that the unconstrained first
        move in this state is zero, i.e. the MPC starts by holding the input another law
        (the capture law) found (no-op without integral action; setup-time cost)."""
        if not self.integral:
            return

        def first_move(z: float) -> float:  # the closed form's du_0, affine in z
            self.z = z
            self._fill_state(y_v, ydot_v_per_s, u_prev_v, d_v)
            self._gradient(r_v, self._fdu)
            v = -(self.k_unc @ self._fdu)
            return float(self._l[0] @ v + self._lx[0] @ self._xi)

        du0 = first_move(0.0)
        per_z = first_move(1.0) - du0
        self.z = -du0 / per_z if abs(per_z) > 1e-12 else 0.0

    def take_over(self, other: object, match_move: bool = False) -> None:
        """Continue where ``other`` (an :class:`MpcController`, or a bank whose ``current``
        member is one) stopped: its integral state and its committed plan, so the first
        move after a switch continues the last one's (a plan of another control horizon:
        its first ``min(M, M_other)`` moves).

        ``match_move`` (a live retune, other weights or horizons on the same model): ``z``
        is chosen instead so that this controller's unconstrained first move, in the state
        ``other`` last solved for and its integral state now, equals ``other``'s (without
        integral action here, ``z`` is copied). Float arithmetic on numbers made at
        construction: nothing is kept, no solve runs.
        """
        src = getattr(other, "current", other)
        if not isinstance(src, MpcController):
            raise TypeError(f"take_over: {type(other).__name__} is not an MPC controller")
        self.z = src.z
        n, m = self.plan_v.size, src.plan_v.size
        if n == m:
            np.copyto(self.plan_v, src.plan_v)
        else:
            self.plan_v.fill(0.0)
            self.plan_v[:min(n, m)] = src.plan_v[:min(n, m)]
        self._plan_pos = min(src._plan_pos, n)
        self.du_v, self.u_cmd_v, self.slack_v = src.du_v, src.u_cmd_v, src.slack_v
        if match_move and self.integral:
            xi = src._xi
            x0, x1, x2 = float(xi[0]), float(xi[1]), float(xi[2])
            r_dev = src._err_v + x0  # r - y_bar of its last step
            w, wr = src._du0_w, src._du0_r
            du_src = w[0] * x0 + w[1] * x1 + w[2] * x2 + wr * r_dev
            if src.integral:
                du_src += w[3] * src.z
            w, wr = self._du0_w, self._du0_r
            rest = w[0] * x0 + w[1] * x1 + w[2] * x2 + wr * r_dev
            if abs(w[3]) > 1e-12:
                self.z = (du_src - rest) / w[3]

    def fallback_du(self, u_prev_v: float) -> float:
        """The fallback move after a failed or late solve.

        The previous optimal plan shifted by one step, clipped to the current move and
        input limits; once the plan is used up (or there never was one), hold (0).
        Also sets ``du_v`` and ``u_cmd_v``.
        """
        s = self.settings
        self._plan_pos += 1
        du = float(self.plan_v[self._plan_pos]) if self._plan_pos < s.control_horizon else 0.0
        if s.du_max_v is not None:
            du = min(max(du, -s.du_max_v), s.du_max_v)
        if s.u_min_v is not None and s.u_max_v is not None:
            du = min(max(du, s.u_min_v - u_prev_v), s.u_max_v - u_prev_v)
        self.du_v = du
        self.u_cmd_v = u_prev_v + du
        return du
