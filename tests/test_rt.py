"""Real-time knobs and clocks: behaviour only (no timing assertions)."""

from __future__ import annotations

import gc
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from maglev_rt.runtime import clock as clock_module
from maglev_rt.runtime import rt as rt_module
from maglev_rt.runtime.clock import RealClock, VirtualClock
from maglev_rt.runtime.rt import apply_realtime, release_realtime
from tests.conftest import inherited_state

ROOT = Path(__file__).resolve().parents[1]
PERMITTED_FIFO = os.geteuid() == 0  # root here; else SCHED_FIFO is refused (one warning)


def child_policy() -> str:
    """``POLICY PRIORITY`` of a process started from this thread."""
    code = "import os; print(os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30).stdout.strip()


def test_permitted_knobs_are_applied_and_refused_ones_warn_once() -> None:
    before = inherited_state()
    rep = apply_realtime(timer_slack_ns=1, cpu_affinity=(min(os.sched_getaffinity(0)),),
                         gc_freeze=True, switch_interval_s=0.0002)
    try:
        assert any("timer slack" in a for a in rep.applied)
        assert any("CPU affinity" in a for a in rep.applied)
        assert any("gc frozen" in a for a in rep.applied)
        assert sys.getswitchinterval() == pytest.approx(0.0002)
        assert gc.isenabled()
        bad = apply_realtime(cpu_affinity=(4096,))
        assert len(bad.warnings) == 1 and "4096" in bad.warnings[0]
    finally:
        release_realtime(True, rep)
    assert inherited_state() == before  # slack, affinity and switch interval put back


def _dma_latency_us() -> int:
    """The PM QoS CPU latency in force (the smallest request held), us."""
    with open(rt_module.DMA_LATENCY_PATH, "rb") as f:
        return int.from_bytes(f.read(4), sys.byteorder, signed=True)


@pytest.mark.skipif(not os.access("/dev/cpu_dma_latency", os.R_OK | os.W_OK),
                    reason="/dev/cpu_dma_latency needs root (or is absent in this container)")
def test_cpu_dma_latency_is_held_while_the_loop_runs_and_dropped_after() -> None:
    """The request is in force from apply_realtime until release_realtime (the file held
    open), unless another process (e.g. a cyclictest) holds a lower one meanwhile."""
    before = _dma_latency_us()
    rep = apply_realtime(cpu_dma_latency_us=0)
    try:
        assert rep.applied == ["cpu_dma_latency 0 us"] and not rep.warnings
        assert _dma_latency_us() == 0
    finally:
        release_realtime(False, rep)
    assert "cpu_dma_latency_fd" not in rep.previous
    assert _dma_latency_us() in (before, 0)  # 0 only if someone else holds it now


def test_a_refused_cpu_dma_latency_is_one_warning(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(rt_module, "DMA_LATENCY_PATH", str(tmp_path / "absent" / "file"))
    rep = apply_realtime(cpu_dma_latency_us=0)
    assert not rep.applied and len(rep.warnings) == 1 and "cpu_dma_latency" in rep.warnings[0]
    release_realtime(False, rep)
    assert apply_realtime(cpu_dma_latency_us=-1).applied == []  # -1 leaves it


def test_sched_fifo_in_a_child_process() -> None:
    """SCHED_FIFO applies to the calling thread; try it in a child, not in pytest."""
    code = ("from maglev_rt.runtime.rt import apply_realtime; import os;"
            "r = apply_realtime(sched_fifo=True, fifo_priority=10);"
            "p = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK;"
            "print('FIFO' if p == os.SCHED_FIFO else 'OTHER', r.warnings)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=30).stdout
    if os.geteuid() == 0:
        assert out.startswith("FIFO") or "could not switch to SCHED_FIFO" in out
    else:
        assert "could not switch to SCHED_FIFO" in out


def test_real_clock_sleep_spin_never_returns_early() -> None:
    clock = RealClock("sleep-spin", 0.0002)
    for _ in range(20):
        deadline = clock.now_ns() + 1_000_000
        clock.sleep_until(deadline)
        assert clock.now_ns() >= deadline


class _FakeWait:
    """The clock's compiled wait replaced by a recorder on a fake clock: a wait jumps to
    its wake time, a read advances 0.1 us (so a spin ends)."""

    def __init__(self, clock: RealClock, monkeypatch: pytest.MonkeyPatch) -> None:
        self.now_ns = 10**12
        self.waits: list[tuple[int, int]] = []
        monkeypatch.setattr(time, "monotonic_ns", self.monotonic_ns)
        monkeypatch.setattr(clock, "_sleep_until", self.wait)

    def monotonic_ns(self) -> int:
        self.now_ns += 100
        return self.now_ns

    def wait(self, wake_ns: int, slice_ns: int) -> None:
        self.waits.append((wake_ns, slice_ns))
        self.now_ns = max(self.now_ns, wake_ns)


@pytest.mark.parametrize(("wake", "slice_s"), [("sleep", 0.0001), ("sleep-spin", 0.0001),
                                               ("sleep-spin", 0.0)])
def test_real_clock_waits_until_the_spin_in_its_slices(monkeypatch: pytest.MonkeyPatch,
                                                       wake: str, slice_s: float) -> None:
    """The wait goes to ``spin_s`` before the deadline (the deadline itself without a
    spin) with the clock's slice; the spin reaches the deadline; none when already late."""
    clock = RealClock(wake, 0.0002, sleep_slice_s=slice_s)
    fake = _FakeWait(clock, monkeypatch)
    deadline = fake.now_ns + 3_000_000
    clock.sleep_until(deadline)
    spin = 200_000 if wake == "sleep-spin" else 0
    assert fake.waits == [(deadline - spin, round(slice_s * 1e9))]
    assert fake.now_ns >= deadline
    clock.sleep_until(fake.now_ns - 1000)  # already late: no wait at all
    assert len(fake.waits) == 1


def test_real_clock_in_slices_never_returns_early() -> None:
    """Without a spin to hide it: the sliced sleep itself reaches the deadline."""
    clock = RealClock("sleep", sleep_slice_s=0.0001)
    for _ in range(20):
        deadline = clock.now_ns() + 1_000_000
        clock.sleep_until(deadline)
        assert clock.now_ns() >= deadline


def test_real_clock_refuses_a_negative_slice() -> None:
    with pytest.raises(ValueError, match="sleep_slice_s"):
        RealClock("sleep-spin", 0.0002, sleep_slice_s=-0.0001)
    with pytest.raises(ValueError, match="slice_ns"):
        clock_module.wait_until(0, -1)


@pytest.mark.parametrize(("stub", "message"), [
    ("None", "is not built"), ("types.SimpleNamespace(ABI=0)", "is stale (ABI 0")])
def test_the_clock_without_its_compiled_wait_says_how_to_rebuild(stub: str,
                                                                 message: str) -> None:
    """The compiled wait is required: missing or stale, importing the clock raises an
    ImportError that says to rebuild with ``pip install -e .``."""
    code = ("import sys, types; sys.modules['maglev_rt.runtime._wait'] = " + stub + "\n"
            "try:\n    import maglev_rt.runtime.clock\n"
            "except ImportError as e:\n    print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60).stdout
    assert message in out and "pip install -e ." in out, out


def _voluntary_switches() -> int:
    """This thread's voluntary context switches so far (one per sleep that slept)."""
    for line in Path("/proc/thread-self/status").read_text().splitlines():
        if line.startswith("voluntary_ctxt_switches"):
            return int(line.split()[1])
    raise AssertionError("no voluntary_ctxt_switches in /proc/thread-self/status")


def test_the_wait_sleeps_in_slices_and_releases_the_gil() -> None:
    """Real time: a 30 ms wait in 0.1 ms slices sleeps many times (one
    voluntary context switch each; about 200 here, each slice lasting its 0.1 ms plus the
    timer slack), in one piece once; neither returns before
    the wake time; another Python thread runs meanwhile (the GIL is released)."""
    sleep_until = clock_module.wait_until
    for slice_ns, few, many in ((100_000, 3, 10**6), (0, 0, 2)):
        before = _voluntary_switches()
        wake = time.monotonic_ns() + 30_000_000
        sleep_until(wake, slice_ns)
        assert time.monotonic_ns() >= wake
        assert few <= _voluntary_switches() - before <= many, slice_ns
    stamps: list[int] = []
    stop = threading.Event()

    def count() -> None:
        while not stop.is_set():
            stamps.append(time.monotonic_ns())

    interval = sys.getswitchinterval()
    sys.setswitchinterval(0.0005)  # the GIL comes back to this thread within 0.5 ms
    t = threading.Thread(target=count)
    t.start()
    try:
        while not stamps:  # the thread is up
            time.sleep(0.001)
        start = time.monotonic_ns()
        wake = start + 30_000_000
        sleep_until(wake, 100_000)
    finally:
        stop.set()
        t.join()
        sys.setswitchinterval(interval)
    # it ran while this thread waited: a wait holding the GIL would leave no stamp between
    # 10 ms after the start (it began well before) and 5 ms before its end
    assert any(start + 10_000_000 < x < wake - 5_000_000 for x in stamps)


def test_a_signal_between_two_wait_slices_ends_the_wait_at_once() -> None:
    """A signal sent to the waiting thread at any instant of a sliced wait, also between two
    slices, has its handler run at once: a handler that raises ends a 5 s wait within
    milliseconds, 40 times in a row at instants 2-8.3 ms into the wait (the slices are
    ppolls that unblock the signals atomically; with one clock_nanosleep per slice a
    signal between two slices waited for the whole wait, 56 of 100 times). The margin (5 s
    against a few ms) holds on a loaded machine."""

    class StopError(Exception):
        pass

    def boom(signum: int, frame: object) -> None:
        raise StopError

    old = signal.signal(signal.SIGALRM, boom)
    me = threading.get_ident()
    try:
        for i in range(40):
            t = threading.Timer(0.002 + (i % 10) * 0.0007, signal.pthread_kill,
                                (me, signal.SIGALRM))
            start = time.monotonic()
            with pytest.raises(StopError):  # (a signal before the wait starts raises too)
                t.start()
                clock_module.wait_until(time.monotonic_ns() + 5_000_000_000, 100_000)
            t.join()
            assert time.monotonic() - start < 2.5, i
    finally:
        signal.signal(signal.SIGALRM, old)


def test_compiled_wait_runs_signal_handlers_and_ends_on_their_exception() -> None:
    """A signal during the compiled wait: its handler runs and the wait goes on to its
    end; a handler that raises ends the wait with that exception (as ``time.sleep``)."""
    sleep_until = clock_module.wait_until
    seen: list[int] = []
    handled_at: list[int] = []

    class RaisedError(Exception):
        pass

    def note(signum: int, frame: object) -> None:
        seen.append(signum)
        handled_at.append(time.monotonic_ns())

    def boom(signum: int, frame: object) -> None:
        raise RaisedError

    def alarm_this_thread_in_5_ms() -> threading.Timer:
        # to this thread: a process-directed signal may be taken by another thread (one
        # an earlier test left running), which does not interrupt this thread's sleep
        me = threading.get_ident()
        t = threading.Timer(0.005, signal.pthread_kill, (me, signal.SIGALRM))
        t.start()
        return t

    old = signal.signal(signal.SIGALRM, note)
    timers: list[threading.Timer] = []
    try:
        timers.append(alarm_this_thread_in_5_ms())
        wake = time.monotonic_ns() + 30_000_000
        sleep_until(wake, 100_000)
        assert seen == [signal.SIGALRM] and time.monotonic_ns() >= wake
        assert handled_at[0] < wake  # during the wait, not after it
        signal.signal(signal.SIGALRM, boom)
        timers.append(alarm_this_thread_in_5_ms())
        long_wake = time.monotonic_ns() + 10_000_000_000
        with pytest.raises(RaisedError):
            sleep_until(long_wake, 0)  # 10 s, ended by the handler's exception
        assert time.monotonic_ns() < long_wake
    finally:
        for t in timers:
            t.cancel()
            t.join()
        signal.signal(signal.SIGALRM, old)


def test_virtual_clock_jumps_and_never_goes_back() -> None:
    c = VirtualClock()
    c.sleep_until(5_000_000)
    assert c.now_ns() == 5_000_000
    c.sleep_until(1_000)
    assert c.now_ns() == 5_000_000
    t0 = time.perf_counter()
    c.sleep_until(10**15)  # a virtual day passes at once
    assert time.perf_counter() - t0 < 1.0 and c.now_ns() == 10**15


def test_unknown_wake_strategy_is_refused() -> None:
    with pytest.raises(ValueError, match="sleep-spin"):
        RealClock("busy")


def _fifo_child(value: str, drop_to_nobody: bool) -> str:
    drop = "os.setgid(65534); os.setuid(65534)\n" if drop_to_nobody else ""
    code = ("import os\n"
            "from maglev_rt.runtime.rt import apply_realtime\n"  # imported before dropping
            + drop
            + f"r = apply_realtime(sched_fifo={value}, fifo_priority=10)\n"
            "p = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK\n"
            "print('FIFO' if p == os.SCHED_FIFO else 'OTHER')\n"
            "print(len(r.warnings)); print(*r.warnings, sep='\\n')\n")
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=30, cwd=os.getcwd()).stdout


def test_sched_fifo_auto_when_permitted() -> None:
    """``"auto"`` (the default) switches to SCHED_FIFO where permitted, silently."""
    out = _fifo_child('"auto"', False).splitlines()
    if out[0] == "OTHER":  # this machine does not permit it (no root / CAP_SYS_NICE)
        assert out[1] == "1" and 'loop.sched_fifo = "auto"' in out[2]
    else:
        assert out[:2] == ["FIFO", "0"]


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_sched_fifo_auto_not_permitted_warns_once_and_uses_the_normal_scheduler() -> None:
    out = _fifo_child('"auto"', True).splitlines()
    assert out[0] == "OTHER" and out[1] == "1", out
    assert 'loop.sched_fifo = "auto": SCHED_FIFO not permitted' in out[2]
    assert "running under the normal scheduler" in out[2]
    off = _fifo_child("False", True).splitlines()
    assert off[:2] == ["OTHER", "0"]  # false: not even tried


def test_sched_fifo_rejects_other_values() -> None:
    with pytest.raises(ValueError, match="sched_fifo"):
        apply_realtime(sched_fifo="yes")


def test_real_clock_warms_once_in_the_spin_and_never_when_late() -> None:
    calls: list[int] = []

    def warm() -> None:
        calls.append(time.monotonic_ns())

    clock = RealClock("sleep-spin", 0.0002)
    deadline = clock.now_ns() + 2_000_000
    clock.sleep_until(deadline, warm)
    assert clock.now_ns() >= deadline and len(calls) == 1
    assert calls[0] >= deadline - 1_000_000  # after the sleep, in the spin window
    clock.sleep_until(clock.now_ns() - 1000, warm)  # already late: straight on
    assert len(calls) == 1
    RealClock("sleep").sleep_until(clock.now_ns() + 1_000_000, warm)  # no spin, no warm
    VirtualClock().sleep_until(10, warm)
    assert len(calls) == 1


def test_in_process_run_leaves_the_calling_thread_as_it_was(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``maglev_rt.cli.main(["run", ...])`` on the real clock, in-process (a library user,
    or a test): the control thread ran under SCHED_FIFO 50 with 1 ns of timer slack, and
    afterwards the calling thread is exactly as before, so the processes it starts later
    run under the normal scheduler. (Left under SCHED_FIFO, every later process inherited
    it: chromium then starved the daemon's writer and the browser test saw no data.)"""
    from maglev_rt.cli import main

    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'[control]\nsocket_path = "{tmp_path / "ctl.sock"}"\n'
                   '[telemetry]\nenabled = false\n'
                   f'[loop]\ncpu_affinity = [{min(os.sched_getaffinity(0))}]\n')
    before, child_before = inherited_state(), child_policy()
    stats = tmp_path / "s.json"
    rc = main(["run", "--config", str(cfg), "--clock", "real", "--duration", "0.5",
               "--quiet", "--stats-json", str(stats)])
    assert rc == 0, capsys.readouterr().err
    applied = json.loads(stats.read_text())["realtime"]["applied"]
    assert any("CPU affinity" in a for a in applied) and any("slack" in a for a in applied)
    if PERMITTED_FIFO:
        assert any("SCHED_FIFO" in a for a in applied), applied
    assert inherited_state() == before
    assert child_policy() == child_before == "0 0"


@pytest.mark.skipif(not PERMITTED_FIFO, reason="SCHED_FIFO needs root here")
def test_a_process_started_from_the_control_thread_does_not_inherit_sched_fifo() -> None:
    """While the knobs are applied, a process started from the control thread (the
    daemon's or a library user's) runs under the normal scheduler (SCHED_RESET_ON_FORK),
    and ``release_realtime`` with the report puts the thread back."""
    before = inherited_state()
    rep = apply_realtime(sched_fifo=True, fifo_priority=10, timer_slack_ns=1)
    try:
        assert rep.warnings == []
        assert os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
        assert child_policy() == "0 0"
    finally:
        release_realtime(False, rep)
    assert inherited_state() == before


def test_run_names_its_wait_kernel(tmp_path: Path) -> None:
    """A real-clock run's summary names who slept the wait (``wait_kernel``: the compiled
    wait); a virtual run names none."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[telemetry]\nenabled = false\n[loop]\nsleep_slice_s = 0.0003\n")
    stats = tmp_path / "c.json"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg),
                        "--duration", "0.3", "--no-record", "--quiet", "--stats-json",
                        str(stats)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and json.loads(stats.read_text())["wait_kernel"] == "c", r.stderr
    assert json.loads(stats.read_text())["wait"] == {  # the wait it ran with
        "wake": "sleep-spin", "spin_s": 0.0002, "sleep_slice_s": 0.0003,
        "cpu_dma_latency_us": -1}
    stats = tmp_path / "v.json"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "run", "--clock", "virtual",
                        "--duration", "0.3", "--no-record", "--quiet", "--stats-json",
                        str(stats)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0 and json.loads(stats.read_text())["wait_kernel"] is None


def test_tune_host_chooses_the_lowest_ratio_and_the_cheaper_of_a_tie() -> None:
    from maglev_rt.services.tune_host import choose

    def row(name: str, ratio: float, cpu: float, faults: int = 0) -> dict[str, object]:
        return {"name": name, "ratio_p99_to_back_to_back": ratio, "cpu_cores": cpu,
                "faults": ["x"] * faults}

    rows = [row("a", 1.30, 0.9), row("b", 1.32, 0.1), row("c", 1.0, 0.05, faults=1),
            row("d", 2.0, 0.01)]
    assert choose(rows, 0.05)["name"] == "b"  # within 5 % of a, at a ninth of its CPU
    assert choose(rows, 0.0)["name"] == "a"
    late = [row("configured", 2.0, 0.1) | {"lateness_us": {"p99": 10.0}},
            row("spin", 1.0, 0.9) | {"lateness_us": {"p99": 31.0}},  # over 10 + 20 us
            row("ok", 1.5, 0.2) | {"lateness_us": {"p99": 29.0}}]
    assert choose(late, 0.05)["name"] == "ok"
    with pytest.raises(RuntimeError, match="faulted"):
        choose([row("c", 1.0, 0.1, faults=1)], 0.05)


def test_tune_host_writes_its_keys_into_the_loop_table_and_keeps_the_rest(tmp_path) -> None:
    from maglev_rt.config import load_config
    from maglev_rt.services.tune_host import write_keys

    cfg = tmp_path / "c.toml"
    cfg.write_text("# mine\n[loop]\n# the slice\nsleep_slice_s = 0.0001  # old\n"
                   "[controller]\nrho = 2.0\n")
    write_keys(str(cfg), {"sleep_slice_s": 0.0, "cpu_dma_latency_us": 0})
    text = cfg.read_text()
    assert "# mine" in text and "# the slice" in text and "rho = 2.0" in text
    c = load_config(str(cfg))
    assert c.loop.sleep_slice_s == 0.0 and c.loop.cpu_dma_latency_us == 0
    assert c.controller.rho == 2.0
    bare = tmp_path / "bare.toml"
    bare.write_text("[controller]\nrho = 3.0\n")
    write_keys(str(bare), {"spin_s": 0.001})
    assert load_config(str(bare)).loop.spin_s == 0.001


def test_tune_host_refuses_bad_arguments_all_at_once_with_exit_2(tmp_path) -> None:
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "tune-host", "--seconds", "0",
                        "--rounds", "0", "--only", "nope"], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path, env=os.environ | {"PYTHONPATH": str(ROOT)})
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert all(w in r.stderr for w in ("--seconds", "--rounds", "'nope'")), r.stderr


def test_tune_host_measures_each_candidate_and_writes_the_chosen_wait(tmp_path) -> None:
    """Two candidates, one short round each (real clock, simulated rig): every candidate
    has cycles and a CPU cost, the chosen one's keys are in the snippet and the JSON."""
    out, snip = tmp_path / "th.json", tmp_path / "wait.toml"
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "tune-host", "--seconds", "0.6",
                        "--rounds", "1", "--only", "configured", "one-sleep", "--json",
                        str(out), "--snippet", str(snip)], capture_output=True, text=True,
                       timeout=120, cwd=tmp_path, env=os.environ | {"PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert [c["name"] for c in doc["candidates"]] == ["configured", "one-sleep"]
    for c in doc["candidates"]:
        assert c["cycle_us"]["p99"] > 0 and 0 < c["cpu_cores"] <= 1.5
    assert doc["chosen"] in ("configured", "one-sleep") and doc["back_to_back_p99_us"] > 0
    from maglev_rt.services.tune_host import load_config_text

    wait = load_config_text(snip.read_text(), "wait.toml").loop
    assert {k: getattr(wait, k) for k in doc["loop"]} == doc["loop"]
    assert doc["loop"]["sleep_slice_s"] == (0.0 if doc["chosen"] == "one-sleep" else 0.0001)
