"""One HAL contract, run against every backend that can run here.

* sim: :class:`hal.sim.SimRig` in real time;
* serial: :class:`hal.serial.SerialRig` on a pty, the rig emulator in a thread;
* can: :class:`hal.can.CanRig` on python-can's virtual bus, the emulator in a thread;
* daq: :class:`hal.daq.DaqRig` on ``/dev/comedi0`` (skipped without a card).
"""

from __future__ import annotations

import itertools
import math
import os
import random
import time
from collections.abc import Callable, Iterator

import pytest

from hal.base import (
    STATUS_INVALID,
    STATUS_NAMES,
    STATUS_OK,
    STATUS_STALE,
    Device,
    HalError,
    Sample,
)
from hal.emulator import EmulatorOptions, EmulatorThread
from hal.registry import load_backend
from tests.conftest import default_device

_n = itertools.count()


def _sim() -> tuple[Device, Callable[[], None]]:
    return default_device("sim"), lambda: None


def _serial() -> tuple[Device, Callable[[], None]]:
    e = EmulatorThread(EmulatorOptions(watchdog_s=0.2)).start()
    return default_device("serial", e.path, read_timeout_s=0.02), e.stop


def _can() -> tuple[Device, Callable[[], None]]:
    ch = f"contract-{next(_n)}-{random.getrandbits(32):x}"
    e = EmulatorThread(EmulatorOptions(watchdog_s=0.2), transport="can",
                       can_interface="virtual", can_channel=ch).start()
    return default_device("can", "virtual", ch, read_timeout_s=0.02), e.stop


def _daq() -> tuple[Device, Callable[[], None]]:
    if not os.path.exists("/dev/comedi0"):
        pytest.skip("hardware: no DAQ card here (/dev/comedi0 absent)")
    cls = load_backend("daq")
    return cls(), lambda: None  # type: ignore[call-arg]


FACTORIES = {"sim": _sim, "serial": _serial, "can": _can, "daq": _daq}


@pytest.fixture(params=list(FACTORIES))
def backend(request: pytest.FixtureRequest) -> Iterator[tuple[str, Device]]:
    dev, cleanup = FACTORIES[request.param]()
    try:
        yield request.param, dev
    finally:
        try:
            dev.close()
        finally:
            cleanup()


def read_until_ok(dev: Device, s: Sample, timeout_s: float = 2.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        dev.read(s)
        if s.status == STATUS_OK:
            return
        time.sleep(0.001)
    raise AssertionError(f"{dev.name}: no STATUS_OK sample within {timeout_s} s")


def test_registered_under_its_name(backend: tuple[str, Device]) -> None:
    name, dev = backend
    assert dev.name == name
    assert isinstance(dev, load_backend(name))


def test_read_and_write_before_open_raise_hal_errors(backend: tuple[str, Device]) -> None:
    _, dev = backend
    with pytest.raises(HalError):
        dev.read(Sample())
    with pytest.raises(HalError):
        dev.write(0.0)


def test_close_before_open_and_twice_is_fine(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.close()
    dev.open()
    dev.close()
    dev.close()


def test_sample_filled_in_place(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.open()
    s = Sample()
    before = id(s)
    read_until_ok(dev, s)
    assert id(s) == before
    assert isinstance(s.y_v, float) and math.isfinite(s.y_v) and -10.0 <= s.y_v <= 10.0
    assert isinstance(s.t_ns, int) and s.t_ns > 0
    assert isinstance(s.seq, int) and s.seq >= 0
    assert s.status == STATUS_OK


def test_sequence_and_time_advance(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.open()
    s = Sample()
    seen: list[tuple[int, int]] = []
    for _ in range(5):
        read_until_ok(dev, s)
        seen.append((s.seq, s.t_ns))
        # received when (or after) it was sampled, on the reader's clock: where the loop's
        # sample_to_command_us starts (a backend that left rx_ns at 0 would report uptime)
        assert 0 < s.t_ns <= s.rx_ns, (s.t_ns, s.rx_ns)
        time.sleep(0.006)
    seqs = [q for q, _ in seen]
    times = [t for _, t in seen]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert times == sorted(times)


def test_statuses_and_stale_repeats_last_sample(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.open()
    s = Sample()
    read_until_ok(dev, s)
    prev = (s.y_v, s.t_ns, s.seq)
    for _ in range(30):
        dev.read(s)
        assert s.status in STATUS_NAMES
        if s.status == STATUS_STALE:
            assert (s.y_v, s.t_ns, s.seq) == prev
        elif s.status in (STATUS_OK, STATUS_INVALID):
            assert s.seq > prev[2]
        prev = (s.y_v, s.t_ns, s.seq)


def test_write_within_actuator_range(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.open()
    for u in (-3.0, 5.0, 0.0, 2.5):
        dev.write(u)
    s = Sample()
    read_until_ok(dev, s)


def test_u_applied_follows_the_command(backend: tuple[str, Device]) -> None:
    _, dev = backend
    if not hasattr(dev, "u_applied_v"):
        pytest.skip(f"{dev.name} does not report the applied input")
    dev.open()
    s = Sample()
    end = time.monotonic() + 0.3  # the driver slews at 50 V/s: < 0.2 s for any step
    while time.monotonic() < end:
        dev.write(1.0)
        dev.read(s)
        time.sleep(0.004)
    read_until_ok(dev, s)
    assert dev.u_applied_v == pytest.approx(1.0, abs=1e-3)


def test_read_after_close_raises_and_reopen_works(backend: tuple[str, Device]) -> None:
    _, dev = backend
    dev.open()
    s = Sample()
    read_until_ok(dev, s)
    dev.close()
    with pytest.raises(HalError):
        dev.read(s)
    dev.open()
    read_until_ok(dev, s)


def test_context_manager_and_counters(backend: tuple[str, Device]) -> None:
    _, dev = backend
    with dev as d:
        assert d is dev
        s = Sample()
        read_until_ok(dev, s)
        c = dev.counters()
        assert isinstance(c, dict)
        assert all(isinstance(k, str) and isinstance(v, int) for k, v in c.items())
    with pytest.raises(HalError):
        dev.read(Sample())
