"""The QP warm start's compiled walk (``_qpkernel.c``): loaded, its ABI checked.

What it does and why it is compiled: docs/architecture.md, "One QP walk". A missing or
stale build is an ``ImportError`` that says how to rebuild it.

``Walker(s, b, kkt_all, f, x, piv_min, cache_size, max_changes, primal_tol, dual_tol,
kkt_rtol, exact_resid)`` (float64, C-contiguous; positional):

- ``s``, ``b``, ``kkt_all``: the stack ``(2 na, n)``, its bounds ``(2 na,)`` (refreshed in
  place by the caller) and ``[H, S'; S, 0]`` ``(n + 2 na, n + 2 na)``;
- ``f``, ``x``: ``(n,)`` the QP's gradient (written by the caller) and the answer (written
  by the walk on a certificate); these five are held, not copied, for the walker's life;
- ``piv_min``: ``(2 na,)`` each row's pivot floor for the dependence test;
- ``cache_size``: sets kept (at least 8; the oldest evicted first); ``max_changes``:
  active-set changes per walk; then the certificate's tolerances.

The caller inserts the empty set (``insert(rows, H^-1)``) and calls ``set_empty()`` before
the first ``solve``.
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

#: The extension's ABI this module speaks (``_qpkernel.c``'s ``ABI``).
ABI = 4
_REBUILD = "rebuild it with pip install -e . (a C compiler is needed: apt-get install gcc)"


def _load() -> ModuleType:
    """The extension module, or an ``ImportError`` saying how to build it."""
    try:
        mod = importlib.import_module("maglev_rt.control._qpkernel")
    except ImportError as e:
        raise ImportError(f"the compiled QP kernel maglev_rt.control._qpkernel is not built "
                          f"({e}); {_REBUILD}") from e
    if getattr(mod, "ABI", None) != ABI:
        raise ImportError(f"the compiled QP kernel is stale (ABI {getattr(mod, 'ABI', '?')}, "
                          f"expected {ABI}); {_REBUILD}")
    return mod


_MOD = _load()
#: The compiled walk over the stack (its arguments: the module docstring).
Walker: Any = _MOD.Walker
#: ``Checker(s, b, f, x)``: the QP's data check ``data()`` (1: ``f`` has a NaN or an
#: infinity, 4: ``b`` a NaN or ``-inf``) and answer check ``answer(tol)`` (2: ``x`` not finite,
#: 3: a row of ``s x - b`` above ``tol``), 0 when passed; the four arrays held, not copied.
Checker: Any = _MOD.Checker

#: ``Walker.solve`` / ``walk_from`` results: the current set certified, the walk certified
#: a set, the walk failed (cap, a bad or dependent set, no certificate), the deadline passed.
WALK_WARM, WALK_CONTINUED, WALK_FAILED, WALK_TIME = 0, 1, 2, 3
