"""Suite-wide rules for skips: a missing package skips on a bare machine and fails in CI.

Tests that need an optional Debian package or tool are marked
``@pytest.mark.requires("chromium")`` (names in :data:`REQUIREMENTS`, each with the
package to install). On a machine without it the test skips, naming the package. With
``MAGLEV_RT_REQUIRE_ALL=1`` (set by ``.ci/run``) a missing requirement is a failure, and so
is any other skip whose reason does not start with ``hardware:``: in CI only skips for
absent hardware (a DAQ card, SocketCAN) remain, and they are listed by name at the end.

A test must leave pytest's thread as it found it (:func:`inherited_state`): a scheduling
policy, priority, CPU affinity or timer slack left behind is inherited by every process a
later test starts, so the test that changed it fails (a run of ``maglev_rt.cli.main`` that
left SCHED_FIFO 50 behind once made the browser test fail only after it).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import importlib.util
import inspect
import os
import shutil
import sys
import tracemalloc
from collections.abc import Callable, Iterator
from typing import Any

import pytest

STRICT = os.environ.get("MAGLEV_RT_REQUIRE_ALL") == "1"
HARDWARE = "hardware:"


def _libcomedi() -> bool:
    from hal.daq import FALLBACK_SONAME

    for name in (ctypes.util.find_library("comedi"), FALLBACK_SONAME):
        if name:
            try:
                ctypes.CDLL(name)
                return True
            except OSError:
                pass
    return False


def _which(cmd: str) -> Callable[[], bool]:
    return lambda: shutil.which(cmd) is not None


def _module(name: str) -> Callable[[], bool]:
    return lambda: importlib.util.find_spec(name) is not None


#: name -> (is it here?, how to install it)
REQUIREMENTS: dict[str, tuple[Callable[[], bool], str]] = {
    "libcomedi": (_libcomedi, "apt-get install libcomedi0"),
    "chromium": (lambda: os.path.exists("/usr/bin/chromium"), "apt-get install chromium"),
    "playwright": (_module("playwright"), "pip install playwright, in the dev extra"),
    "cyclictest": (_which("cyclictest"), "apt-get install rt-tests"),
    "cc": (_which("cc"), "apt-get install gcc"),
    "make": (_which("make"), "apt-get install make"),
    "arm-none-eabi-gcc": (_which("arm-none-eabi-gcc"),
                          "apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi"),
    "qemu-system-arm": (_which("qemu-system-arm"), "apt-get install qemu-system-arm"),
    "systemd-analyze": (_which("systemd-analyze"), "apt-get install systemd"),
}


def inherited_state() -> tuple[object, ...]:
    """What a process started from this thread inherits: scheduling policy (with its
    reset-on-fork flag) and priority, CPU affinity, timer slack in ns; and this
    interpreter's thread switch interval."""
    libc = ctypes.CDLL(None)
    return (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority,
            sorted(os.sched_getaffinity(0)), libc.prctl(30, 0, 0, 0, 0),  # PR_GET_TIMERSLACK
            sys.getswitchinterval())


def restore_inherited_state(state: tuple[object, ...]) -> None:
    """Put back what :func:`inherited_state` returned."""
    policy, priority, cpus, slack_ns, switch_s = state
    assert isinstance(policy, int) and isinstance(priority, int)
    assert isinstance(cpus, list) and isinstance(slack_ns, int) and isinstance(switch_s, float)
    os.sched_setscheduler(0, policy, os.sched_param(priority))
    os.sched_setaffinity(0, cpus)
    ctypes.CDLL(None).prctl(29, ctypes.c_ulong(slack_ns), 0, 0, 0)  # PR_SET_TIMERSLACK
    sys.setswitchinterval(switch_s)


@pytest.fixture(autouse=True)
def _leaves_the_thread_as_it_was() -> Iterator[None]:
    before = inherited_state()
    yield
    after = inherited_state()
    if after != before:
        restore_inherited_state(before)  # the later tests start clean
        names = ("scheduling policy", "priority", "CPU affinity", "timer slack (ns)",
                 "switch interval (s)")
        diff = "; ".join(f"{n} {b} -> {a}" for n, b, a in zip(names, before, after,
                                                                strict=True) if a != b)
        pytest.fail(f"the test left pytest's thread changed ({diff}): every process a later "
                    "test starts would inherit it", pytrace=False)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers", "requires(*names): needs optional packages or tools (see tests/conftest.py)")


def kept_bytes(call: Callable[[], object], times: int) -> int:
    """What ``times`` calls of ``call`` keep, in bytes: tracemalloc's traced total after
    the calls minus before them (a value replaced in place shows once, growth per call
    shows ``times`` over)."""
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        for _ in range(times):
            call()
        return tracemalloc.get_traced_memory()[0] - base
    finally:
        tracemalloc.stop()


def missing(name: str) -> str | None:
    """The skip reason if requirement ``name`` is absent here, else None."""
    present, install = REQUIREMENTS[name]
    return None if present() else f"{name} is not installed ({install})"


def pytest_runtest_setup(item: pytest.Item) -> None:
    for mark in item.iter_markers("requires"):
        for name in mark.args:
            why = missing(name)
            if why is not None:
                if STRICT:
                    pytest.fail(f"MAGLEV_RT_REQUIRE_ALL=1 and {why}", pytrace=False)
                pytest.skip(why)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]):  # type: ignore[no-untyped-def]
    outcome = yield
    report = outcome.get_result()
    if STRICT and report.skipped and not hasattr(report, "wasxfail"):
        reason = str(report.longrepr[2]) if isinstance(report.longrepr, tuple) else ""
        reason = reason.removeprefix("Skipped: ")
        if not reason.startswith(HARDWARE):
            report.outcome = "failed"
            report.longrepr = (f"MAGLEV_RT_REQUIRE_ALL=1: a skip that is not for absent "
                               f"hardware is a failure in CI: {reason}")


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    skipped = terminalreporter.stats.get("skipped", [])
    if skipped:
        terminalreporter.section(f"{len(skipped)} skipped tests")
        for rep in skipped:
            reason = rep.longrepr[2] if isinstance(rep.longrepr, tuple) else rep.longrepr
            terminalreporter.write_line(f"{rep.nodeid}: {str(reason).removeprefix('Skipped: ')}")


# ------------------------------------------------- components from the schema's defaults


def default_device(backend: str, *args: Any, **changes: Any) -> Any:
    """The ``backend``'s device as the session builds it from the default configuration
    (:func:`~maglev_rt.runtime.session.device_options`), with ``changes``; ``args`` fill the
    constructor's first parameters. A rig link keeps the rig's own watchdog
    (``rig_watchdog_s=None``) unless the test gives one."""
    from hal.registry import load_backend
    from maglev_rt.config import Config, with_overrides
    from maglev_rt.runtime.session import device_options

    cls = load_backend(backend)
    changes.update(zip(inspect.signature(cls).parameters, args, strict=False))
    if backend in ("serial", "can"):
        changes.setdefault("rig_watchdog_s", None)
    cfg = with_overrides(Config(), {"hal.backend": backend})
    return cls(**{**device_options(cfg), **changes})


def default_mpc_settings(**changes: Any) -> Any:
    """The controller's settings of the default configuration, with ``changes``."""
    from maglev_rt.config import Config
    from maglev_rt.runtime.session import mpc_settings

    cfg = Config()
    return dataclasses.replace(mpc_settings(cfg, cfg.loop.period_s), **changes)


def kalman_options(**changes: Any) -> dict[str, Any]:
    """:class:`~maglev_rt.control.estimator.KalmanEstimator`'s keywords from the default
    ``[estimator]``, with ``changes``."""
    from maglev_rt.config.schema import EstimatorConfig

    options = dataclasses.asdict(EstimatorConfig())
    del options["kind"]
    return {**options, **changes}
