"""Real-time knobs for the control thread, applied when configured and permitted (one
warning per knob that is not) and undone after the loop (README, "Loop": ``run`` may be
called in-process, and the calling thread must not stay under ``SCHED_FIFO``, pinned, ...).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import inspect
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30
_MCL_CURRENT = 1
_MCL_FUTURE = 2
#: The PM QoS file: while a process holds it open with a value written, no CPU enters an
#: idle state whose exit latency exceeds that value, us (cyclictest holds it at 0).
DMA_LATENCY_PATH = "/dev/cpu_dma_latency"


@dataclass
class RtReport:
    """What was applied and what was not (one warning per knob that failed)."""

    applied: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    #: What to put back after the loop (:func:`release_realtime`): knob -> previous value.
    previous: dict[str, Any] = field(default_factory=dict)


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name or "libc.so.6", use_errno=True)
    except OSError:
        return None


def apply_realtime(timer_slack_ns: int = 0, sched_fifo: bool | str = False,
                   fifo_priority: int = 50,
                   cpu_affinity: tuple[int, ...] = (), mlockall: bool = False,
                   gc_freeze: bool = False, switch_interval_s: float = 0.0,
                   cpu_dma_latency_us: int = -1) -> RtReport:
    """Apply the knobs to the calling thread/process; never raises for a refused knob.

    Parameters
    ----------
    timer_slack_ns : ``prctl(PR_SET_TIMERSLACK)``, ns (0 leaves the default of 50 us).
    sched_fifo, fifo_priority : ``SCHED_FIFO | SCHED_RESET_ON_FORK`` at this priority (1-99)
        for this thread (``True`` or ``"auto"``: tried, one warning if refused; ``False``:
        not tried).
    cpu_affinity : CPUs to pin the process to (empty leaves it).
    mlockall : lock current and future pages in RAM.
    gc_freeze : collect, then move everything to the permanent generation
        (``gc.freeze``), so a collection never scans the setup's objects; the collector
        stays enabled (the service threads' cyclic garbage must still be reclaimed).
    switch_interval_s : ``sys.setswitchinterval`` (0 leaves Python's 5 ms): bounds how long
        the socket, status and telemetry threads can hold the GIL once the loop wakes.
    cpu_dma_latency_us : write it to ``/dev/cpu_dma_latency`` and hold the file open until
        :func:`release_realtime` (no idle state with a longer exit latency: 0 keeps the CPUs
        polling instead of halting, as cyclictest does; -1 leaves it).
    """
    rep = RtReport()
    if cpu_dma_latency_us >= 0:
        try:
            fd = os.open(DMA_LATENCY_PATH, os.O_WRONLY)
            try:
                os.write(fd, cpu_dma_latency_us.to_bytes(4, sys.byteorder, signed=True))
            except OSError:
                os.close(fd)
                raise
            rep.previous["cpu_dma_latency_fd"] = fd
            rep.applied.append(f"cpu_dma_latency {cpu_dma_latency_us} us")
        except OSError as e:
            rep.warnings.append(f"could not hold {DMA_LATENCY_PATH} at {cpu_dma_latency_us} us"
                                f" ({e}); it needs root")
    if switch_interval_s > 0.0:
        rep.previous["switch_interval_s"] = sys.getswitchinterval()
        sys.setswitchinterval(switch_interval_s)
        rep.applied.append(f"thread switch interval {switch_interval_s * 1e6:g} us")
    libc = _libc() if (timer_slack_ns or mlockall) else None
    if timer_slack_ns:
        old_slack = libc.prctl(_PR_GET_TIMERSLACK, 0, 0, 0, 0) if libc is not None else -1
        if libc is not None and libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(timer_slack_ns),
                                           0, 0, 0) == 0:
            if old_slack > 0:
                rep.previous["timer_slack_ns"] = old_slack
            rep.applied.append(f"timer slack {timer_slack_ns} ns")
        else:
            rep.warnings.append(f"could not set timer slack to {timer_slack_ns} ns "
                                f"({os.strerror(ctypes.get_errno())})")
    if sched_fifo not in (True, False, "auto"):
        raise ValueError(f"sched_fifo={sched_fifo!r}: expected true, false or \"auto\"")
    if sched_fifo:
        try:
            old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK,
                                  os.sched_param(fifo_priority))
            rep.previous["scheduler"] = old
            rep.applied.append(f"SCHED_FIFO priority {fifo_priority}")
        except (OSError, AttributeError) as e:
            how = "not permitted" if isinstance(e, PermissionError) else "refused"
            asked = '"auto"' if sched_fifo == "auto" else "true"
            rep.warnings.append(f"could not switch to SCHED_FIFO priority {fifo_priority} ({e}); "
                                f"running under the normal scheduler (loop.sched_fifo = {asked}:"
                                f" SCHED_FIFO {how}; it needs root or CAP_SYS_NICE / an rtprio"
                                " limit)")
    if cpu_affinity:
        try:
            old_cpus = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(cpu_affinity))
            rep.previous["cpu_affinity"] = old_cpus
            rep.applied.append(f"CPU affinity {sorted(cpu_affinity)}")
        except OSError as e:
            rep.warnings.append(f"could not pin to CPUs {sorted(cpu_affinity)} ({e})")
    if mlockall:
        if libc is not None and libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            rep.applied.append("mlockall")
            rep.previous["mlockall"] = True
        else:
            rep.warnings.append(f"could not lock memory with mlockall "
                                f"({os.strerror(ctypes.get_errno())}); needs root or a "
                                "memlock limit")
    if gc_freeze:
        gc.collect()
        gc.freeze()
        rep.applied.append(f"gc frozen ({gc.get_freeze_count()} objects)")
    return rep


@contextlib.contextmanager
def realtime_knobs(loop_cfg: Any) -> Iterator[list[str]]:
    """The ``[loop]`` section's knobs (every :func:`apply_realtime` argument it has) applied
    around a block, as ``maglev-rt run`` applies them, and undone after; yields the
    warnings (``maglev-rt tune-host``, ``tools.bench_loop``)."""
    params = inspect.signature(apply_realtime).parameters
    rep = apply_realtime(**{k: getattr(loop_cfg, k) for k in params if hasattr(loop_cfg, k)})
    try:
        yield rep.warnings
    finally:
        release_realtime(loop_cfg.gc_freeze, rep)  # every knob back as it was


def release_realtime(gc_freeze: bool, rep: RtReport | None = None) -> None:
    """Undo the knobs after the loop, on the thread that applied them.

    Re-enables the collector's full scans (``gc_freeze``). With ``rep`` (what
    :func:`apply_realtime` returned) every knob it applied is put back as it was: the
    scheduler and priority, timer slack, CPU affinity, locked memory and the thread switch
    interval, and the cpu_dma_latency request is dropped; without it only the switch interval
    goes back to Python's 5 ms.
    """
    prev = rep.previous if rep is not None else {}
    sys.setswitchinterval(prev.get("switch_interval_s", 0.005))
    if "cpu_dma_latency_fd" in prev:  # closing it drops the request
        os.close(prev.pop("cpu_dma_latency_fd"))
    if gc_freeze:
        gc.unfreeze()
    if "scheduler" in prev:
        policy, priority = prev["scheduler"]
        try:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError:  # e.g. the old policy needed a privilege dropped meanwhile
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if "cpu_affinity" in prev:
        os.sched_setaffinity(0, prev["cpu_affinity"])
    libc = _libc() if ("timer_slack_ns" in prev or "mlockall" in prev) else None
    if libc is not None and "timer_slack_ns" in prev:
        libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(prev["timer_slack_ns"]), 0, 0, 0)
    if libc is not None and "mlockall" in prev:
        libc.munlockall()
