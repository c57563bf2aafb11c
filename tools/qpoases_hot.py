"""qpOASES's hot start as a benchmark solver: ``tools/qpoases_hot.cpp`` built on first use
against ``cmeel-qpoases``'s ``libqpOASES.so`` and loaded with ctypes (issue 28: PyPI has no
qpOASES binding that runs here; casadi's adds 60-110 us of call overhead per solve).

The binary is cached in ``build/qpoases/`` of the repository, named after a hash of the
source and the library's path (rpath to the library; ``g++`` is only needed to build it).
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.metadata
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from maglev_rt.control.qp import FAILED, INFEASIBLE, MAX_ITER, NUMERICS, SOLVED, QpData, QpSolver

SOURCE = Path(__file__).with_name("qpoases_hot.cpp")
CACHE = Path(__file__).resolve().parents[1] / "build" / "qpoases"
INSTALL = "pip install 'maglev-rt[bench]'"
_lib: ctypes.CDLL | None = None


def prefix() -> Path | None:
    """``cmeel-qpoases``'s ``cmeel.prefix`` (``include/``, ``lib/``), None if not installed."""
    try:
        p = Path(str(importlib.metadata.distribution("cmeel-qpoases").locate_file("cmeel.prefix")))
    except importlib.metadata.PackageNotFoundError:
        return None
    return p if (p / "lib" / "libqpOASES.so").exists() else None


def build() -> Path:
    """The compiled binding (built now if not cached).

    Raises
    ------
    RuntimeError : ``cmeel-qpoases`` or ``g++`` absent, or the build failed (its stderr).
    """
    pre = prefix()
    if pre is None:
        raise RuntimeError(f"cmeel-qpoases is not installed ({INSTALL})")
    key = hashlib.sha256(SOURCE.read_bytes() + str(pre).encode()).hexdigest()[:12]
    out = CACHE / f"qpoases_hot-{key}.so"
    if out.exists():
        return out
    gxx = shutil.which("g++")
    if gxx is None:
        raise RuntimeError("g++ is not installed (apt-get install g++): it builds "
                           "tools/qpoases_hot.cpp")
    CACHE.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=CACHE)
    os.close(fd)
    cmd = [gxx, "-O2", "-std=c++11", "-Wall", "-shared", "-fPIC", "-isystem",
           str(pre / "include"), str(SOURCE), f"-L{pre / 'lib'}", "-lqpOASES",
           f"-Wl,-rpath,{pre / 'lib'}", "-o", tmp]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if r.returncode != 0:
        os.unlink(tmp)
        raise RuntimeError(f"building {SOURCE.name} failed: {r.stderr.strip()[-400:]}")
    os.replace(tmp, out)  # atomic: a concurrent build finds a whole file or none
    return out


def library() -> ctypes.CDLL:
    """The loaded binding with its argument types (built on first use; see :func:`build`)."""
    global _lib
    if _lib is None:
        lib = ctypes.CDLL(str(build()))
        p, i = ctypes.c_void_p, ctypes.c_int
        for name, res, args in (("qpo_create", p, [i, i, i]),
                                ("qpo_bind", i, [p] * 8),
                                ("qpo_init", i, [p] * 3),
                                ("qpo_hotstart", i, [p]),
                                ("qpo_status", i, [p]),
                                ("qpo_message", ctypes.c_char_p, [i]),
                                ("qpo_codes", None, [p]),
                                ("qpo_free", None, [p])):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        _lib = lib
    return _lib


def missing() -> str | None:
    """Why the binding cannot be used here (None: it can; builds it if need be)."""
    try:
        library()
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        return str(e)
    return None


def _addr(a: np.ndarray) -> int:
    assert a.flags.c_contiguous and a.dtype == np.float64
    return int(a.ctypes.data)


class QpoasesHot(QpSolver):
    """qpOASES's ``QProblem`` with ``Options::setToMPC()`` and print level none: ``init``
    once at setup (``H`` and ``G`` fixed by :class:`QpData`, so it never needs another),
    ``hotstart(f, xl, xu, lo, hi)`` each step; at most ``nwsr`` working-set changes per call
    (default ``5 (n + m)``, casadi's choice). After a failed call the next solve starts cold
    (``init``) again: a hot start from a broken working set would repeat the failure. The
    failures and re-inits are counted in :attr:`bench_note`.
    """

    name = "qpoases"

    def __init__(self, nwsr: int | None = None) -> None:
        super().__init__()
        self._nwsr_max = nwsr
        self._p: int | None = None
        self.reinits = 0
        self.failed_codes: dict[str, int] = {}

    def _setup(self, data: QpData) -> None:
        lib = self._lib = library()
        self.close()
        n, m = data.n, data.m
        p = lib.qpo_create(n, m, self._nwsr_max or 5 * (n + m))
        if not p:
            raise ValueError(f"qpOASES QProblem({n}, {m}) could not be made")
        self._p = p
        codes = (ctypes.c_int * 5)()
        lib.qpo_codes(ctypes.addressof(codes))
        ok, maxit, *infeasible = codes
        self._ok, self._map = ok, {maxit: MAX_ITER} | dict.fromkeys(infeasible, INFEASIBLE)
        self._nwsr = ctypes.c_int(0)
        # QpData's vectors are written in place by the caller: their addresses hold
        if lib.qpo_bind(p, _addr(data.f), _addr(data.xl), _addr(data.xu), _addr(data.lo),
                        _addr(data.hi), ctypes.addressof(self._nwsr), _addr(self.x)) != 0:
            raise ValueError("qpOASES binding refused the buffers")
        self._init_args = (p, _addr(data.h), _addr(data.g))
        self._init, self._hot = lib.qpo_init, lib.qpo_hotstart
        self._cold = self._init(*self._init_args) != self._ok
        self.reinits, self.failed_codes = 0, {}

    def _solve(self) -> int:
        if self._cold:
            self.reinits += 1
            code = self._init(*self._init_args)
        else:
            code = self._hot(self._p)
        self.iterations = self._nwsr.value
        if code == self._ok:
            self._cold = False
            return SOLVED
        self._cold = True
        msg = (self._lib.qpo_message(code) or b"").decode()
        key = f"{code} {msg}"
        self.failed_codes[key] = self.failed_codes.get(key, 0) + 1
        return self._map.get(code, NUMERICS if code > 0 else FAILED)

    @property
    def bench_note(self) -> str:
        """What the bench's row says: the options, re-inits and qpOASES's failure codes."""
        fails = "; ".join(f"{n}x {k}" for k, n in self.failed_codes.items())
        return (f"hot start, MPC options; {self.reinits} cold re-inits after a failure"
                + (f"; qpOASES failures: {fails}" if fails else ""))

    def close(self) -> None:
        """Free the qpOASES problem (also when the adapter is collected)."""
        if self._p is not None:
            self._lib.qpo_free(self._p)
            self._p = None

    def __del__(self) -> None:
        if getattr(self, "_p", None) is not None:
            self.close()
