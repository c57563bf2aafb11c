"""DAQ backend: conversions, the device logic on a fake libcomedi, and the real libcomedi.

Three layers:

* pure conversions (:class:`LinearConversion`, :class:`OutputMap`), also cross-checked
  code by code against the installed libcomedi's own ``comedi_to_phys``/``comedi_from_phys``;
* :class:`DaqRig` open/read/write/close against a fake libcomedi that plays a PCI-1711
  (the driver's subdevices, ranges and flags), injected with ``monkeypatch``;
* the real libcomedi without a card: ``open()`` fails with the device, the error string
  and the driver in the message; a missing library names the Debian package. The full
  read/write test needs the card and skips without it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
import os
import re
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from hal import daq, daq_deadman
from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    Device,
    HalDependencyError,
    HalError,
    HalOpenError,
    HalReadError,
    HalWriteError,
    Sample,
)
from hal.daq import ComediRange, DaqRig, LinearConversion, OutputMap
from tests.conftest import default_device

MAXDATA_12BIT = 4095
ROOT = Path(__file__).resolve().parents[1]
NO_CARD_REASON = "hardware: no /dev/comedi0 (needs the PCI-1711 card and the adv_pci1710 driver)"


def _find_libcomedi() -> ctypes.CDLL | None:
    for name in (ctypes.util.find_library("comedi"), daq.FALLBACK_SONAME):
        if name:
            try:
                return ctypes.CDLL(name)
            except OSError:
                pass
    return None


LIBCOMEDI = _find_libcomedi()
needs_libcomedi = pytest.mark.requires("libcomedi")


# =========================================================================== conversions


@pytest.fixture
def bip10() -> LinearConversion:
    return LinearConversion(-10.0, 10.0, MAXDATA_12BIT)


@pytest.fixture
def uni10() -> LinearConversion:
    return LinearConversion(0.0, 10.0, MAXDATA_12BIT)


def test_bipolar_12bit_edges(bip10: LinearConversion) -> None:
    assert bip10.to_volts(0) == -10.0
    assert bip10.to_volts(MAXDATA_12BIT) == pytest.approx(10.0, abs=1e-12)
    assert bip10.v_per_count == pytest.approx(20.0 / 4095)
    assert bip10.to_volts(2048) == pytest.approx(20.0 / 4095 * 0.5)  # 2047.5 is 0 V
    assert bip10.to_raw(-10.0) == 0
    assert bip10.to_raw(10.0) == MAXDATA_12BIT
    assert bip10.to_raw(0.0) == 2048  # 2047.5 rounds half up, as comedi_from_phys
    assert bip10.to_raw(-1e9) == 0
    assert bip10.to_raw(1e9) == MAXDATA_12BIT
    assert bip10.to_raw(-math.inf) == 0
    assert bip10.to_raw(math.inf) == MAXDATA_12BIT


def test_unipolar_12bit_edges(uni10: LinearConversion) -> None:
    assert uni10.to_volts(0) == 0.0
    assert uni10.to_volts(MAXDATA_12BIT) == pytest.approx(10.0, abs=1e-12)
    assert uni10.to_raw(0.0) == 0
    assert uni10.to_raw(10.0) == MAXDATA_12BIT
    assert uni10.to_raw(5.0) == 2048
    assert uni10.to_raw(2.0) == 819  # 818.999... -> 819
    assert uni10.to_raw(-0.001) == 0
    assert uni10.to_raw(10.001) == MAXDATA_12BIT


@pytest.mark.parametrize("lo_v,hi_v", [(-10.0, 10.0), (0.0, 10.0), (0.0, 5.0), (-0.625, 0.625)])
def test_round_trip_every_code(lo_v: float, hi_v: float) -> None:
    conv = LinearConversion(lo_v, hi_v, MAXDATA_12BIT)
    for raw in range(MAXDATA_12BIT + 1):
        assert conv.to_raw(conv.to_volts(raw)) == raw


@pytest.mark.parametrize("lo_v,hi_v", [(-10.0, 10.0), (0.0, 10.0)])
def test_round_trip_volts_within_half_a_count(lo_v: float, hi_v: float) -> None:
    conv = LinearConversion(lo_v, hi_v, MAXDATA_12BIT)
    n = 10_001
    for i in range(n):
        v = lo_v + (hi_v - lo_v) * i / (n - 1)
        assert abs(conv.to_volts(conv.to_raw(v)) - v) <= conv.v_per_count / 2 + 1e-12


@pytest.mark.parametrize(
    "lo_v,hi_v,maxdata", [(1.0, 1.0, 4095), (2.0, -2.0, 4095), (0.0, math.nan, 4095), (0, 10, 0)]
)
def test_bad_range_rejected(lo_v: float, hi_v: float, maxdata: int) -> None:
    with pytest.raises(ValueError):
        LinearConversion(lo_v, hi_v, maxdata)


def test_output_map_offset_and_counted_clamp(uni10: LinearConversion) -> None:
    amap = OutputMap(uni10, offset_v=5.0, min_v=0.0, max_v=10.0)
    assert amap.output_v(-3.0) == 2.0
    assert amap.output_v(5.0) == 10.0
    assert amap.to_raw(0.0) == 2048
    assert amap.to_raw(-3.0) == 819
    assert amap.clamp_count == 0
    assert amap.output_v(5.5) == 10.0
    assert amap.output_v(-5.5) == 0.0
    assert amap.to_raw(math.inf) == MAXDATA_12BIT
    assert amap.to_raw(-math.inf) == 0
    assert amap.clamp_count == 4
    with pytest.raises(ValueError):
        amap.to_raw(math.nan)
    assert amap.clamp_count == 4


def test_output_map_narrow_limits(uni10: LinearConversion) -> None:
    amap = OutputMap(uni10, offset_v=5.0, min_v=2.0, max_v=8.0)
    assert amap.output_v(-4.0) == 2.0
    assert amap.output_v(4.0) == 8.0
    assert amap.clamp_count == 2


def test_output_map_limits_must_fit_range() -> None:
    uni5 = LinearConversion(0.0, 5.0, MAXDATA_12BIT)
    with pytest.raises(ValueError, match="outside the output range"):
        OutputMap(uni5, offset_v=5.0, min_v=0.0, max_v=10.0)
    with pytest.raises(ValueError):
        OutputMap(uni5, offset_v=0.0, min_v=3.0, max_v=3.0)


# ------------------------------------------------- against libcomedi's own conversions


@pytest.fixture
def comedi_phys() -> Iterator[tuple[Any, Any, Any]]:
    assert LIBCOMEDI is not None
    to_phys = LIBCOMEDI.comedi_to_phys
    to_phys.restype = ctypes.c_double
    to_phys.argtypes = [ctypes.c_uint, ctypes.POINTER(ComediRange), ctypes.c_uint]
    from_phys = LIBCOMEDI.comedi_from_phys
    from_phys.restype = ctypes.c_uint
    from_phys.argtypes = [ctypes.c_double, ctypes.POINTER(ComediRange), ctypes.c_uint]
    oor = LIBCOMEDI.comedi_set_global_oor_behavior
    oor.restype = ctypes.c_int
    oor.argtypes = [ctypes.c_int]
    old = oor(0)  # COMEDI_OOR_NUMBER
    try:
        yield to_phys, from_phys, oor
    finally:
        oor(old)


@needs_libcomedi
@pytest.mark.parametrize("lo_v,hi_v", [(-10.0, 10.0), (0.0, 10.0), (0.0, 5.0), (-1.25, 1.25)])
def test_matches_libcomedi_every_code(
    comedi_phys: tuple[Any, Any, Any], lo_v: float, hi_v: float
) -> None:
    to_phys, from_phys, oor = comedi_phys
    rng = ComediRange(lo_v, hi_v, 0)
    conv = LinearConversion(rng.min, rng.max, MAXDATA_12BIT)
    for raw in range(MAXDATA_12BIT + 1):
        assert conv.to_volts(raw) == to_phys(raw, ctypes.byref(rng), MAXDATA_12BIT)
    n = 20_001
    for i in range(n):
        v = lo_v - 1.0 + (hi_v - lo_v + 2.0) * i / (n - 1)  # spans past both rails
        assert conv.to_raw(v) == from_phys(v, ctypes.byref(rng), MAXDATA_12BIT), v
    # comedilib's own out-of-range rule (COMEDI_OOR_NAN) marks exactly the rail codes
    # DaqRig.read flags (raw <= 0 or raw >= maxdata).
    oor(1)
    for raw in (0, 1, 2047, MAXDATA_12BIT - 1, MAXDATA_12BIT):
        rail = raw <= 0 or raw >= MAXDATA_12BIT
        assert math.isnan(to_phys(raw, ctypes.byref(rng), MAXDATA_12BIT)) == rail


# =========================================================================== fake card

SDF_GROUND, SDF_COMMON = 0x0010_0000, 0x0020_0000


class FakeComedi:
    """Plays libcomedi on a PCI-1711 under adv_pci1710 (subdevices, ranges, flags).

    Its device node is a file (``node``: a new temporary one by default); the analog
    outputs' codes are kept in it (4 bytes little-endian per channel, from offset 0), so a
    fake in another process opening the same file (a dead-man) drives the same outputs."""

    AI_RANGES = ((-10.0, 10.0), (-5.0, 5.0), (-2.5, 2.5), (-1.25, 1.25), (-0.625, 0.625))
    AO_RANGES = ((0.0, 5.0), (0.0, 10.0))
    TYPES = (1, 2, 3, 4, 6)  # AI, AO, DI, DO, counter
    HANDLE = 0x5EED

    def __init__(self, node: Path | None = None) -> None:
        self._keep: list[ComediRange] = []
        self.err = 0
        self.raws: list[int] = []
        self.writes: list[tuple[int, int, int, int, int]] = []
        self.dio: list[tuple[int, int, int]] = []
        self.refs: list[Any] = []
        self.fail_read = False
        self.fail_write = False
        self.closed = 0
        # the card's device node: a file the fake opens like comedi_open opens the node
        if node is None:
            node_fd, name = tempfile.mkstemp(prefix="fake-comedi-")
            os.close(node_fd)
            node = Path(name)
        self.node_path = node
        self.fd = -1

    def open(self, path: bytes) -> int | None:
        if path != b"/dev/comedi0":
            self.err = errno.ENOENT
            return None
        self.fd = os.open(self.node_path, os.O_RDWR)
        return self.HANDLE

    def close(self, dev: ctypes.c_void_p) -> int:
        assert dev.value == self.HANDLE
        self.closed += 1
        os.close(self.fd)
        self.fd = -1
        return 0

    def fileno(self, dev: ctypes.c_void_p) -> int:
        return self.fd

    def errno(self) -> int:
        return self.err

    def strerror(self, err: int) -> bytes:
        return os.strerror(err).encode()

    def get_n_subdevices(self, dev: Any) -> int:
        return len(self.TYPES)

    def get_subdevice_type(self, dev: Any, sub: int) -> int:
        return self.TYPES[sub]

    def get_subdevice_flags(self, dev: Any, sub: int) -> int:
        return SDF_GROUND | SDF_COMMON

    def get_n_channels(self, dev: Any, sub: int) -> int:
        return 2 if sub == 1 else 16  # 16 AI, 2 AO, 16 DI, 16 DO

    def _ranges(self, sub: int) -> tuple[tuple[float, float], ...]:
        return self.AI_RANGES if sub == 0 else self.AO_RANGES

    def get_n_ranges(self, dev: Any, sub: int, chan: int) -> int:
        return len(self._ranges(sub))

    def get_range(self, dev: Any, sub: int, chan: int, rng: int) -> Any:
        ranges = self._ranges(sub)
        if rng >= len(ranges):
            return ctypes.POINTER(ComediRange)()
        r = ComediRange(ranges[rng][0], ranges[rng][1], 0)
        self._keep.append(r)
        return ctypes.pointer(r)

    def get_maxdata(self, dev: Any, sub: int, chan: int) -> int:
        return MAXDATA_12BIT

    def get_driver_name(self, dev: Any) -> bytes:
        return b"adv_pci1710"

    def get_board_name(self, dev: Any) -> bytes:
        return b"pci1711"

    def data_read(self, dev: Any, sub: int, chan: int, rng: int, aref: int, ref: Any) -> int:
        self.refs.append(ref)
        if self.fail_read:
            self.err = errno.ETIME
            return -1
        ref._obj.value = self.raws.pop(0) if self.raws else 2048  # then a sphere at rest
        return 1

    def data_write(self, dev: Any, sub: int, chan: int, rng: int, aref: int, raw: int) -> int:
        if self.fail_write:
            self.err = errno.EIO
            return -1
        self.writes.append((sub, chan, rng, aref, raw))
        os.pwrite(self.fd, raw.to_bytes(4, "little"), 4 * chan)
        return 1

    def dio_config(self, dev: Any, sub: int, chan: int, direction: int) -> int:
        return 1

    def dio_write(self, dev: Any, sub: int, chan: int, bit: int) -> int:
        if self.TYPES[sub] != 4:
            self.err = errno.EINVAL
            return -1
        self.dio.append((sub, chan, bit))
        return 1


def ao_code(node: Path, chan: int = 0) -> int:
    """The code a (fake) card's output channel holds now."""
    return int.from_bytes(node.read_bytes()[4 * chan:4 * chan + 4].ljust(4, b"\0"), "little")


class NoDeadMan:
    """Stands in for :func:`hal.daq_deadman.start` in-process: the shared page only."""

    def __init__(self, **kwargs: Any) -> None:
        self.kwargs = kwargs
        self.beat = daq_deadman.Beat()
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> FakeComedi:
    f = FakeComedi()
    monkeypatch.setattr(daq, "_bind_comedi", lambda library: f)
    monkeypatch.setattr(daq, "start_deadman", NoDeadMan)
    return f


class Clock:
    def __init__(self) -> None:
        self.t_ns = 1_000

    def __call__(self) -> int:
        self.t_ns += 5_000_000
        return self.t_ns


def test_is_a_device() -> None:
    assert DaqRig.name == "daq"
    assert isinstance(default_device("daq"), Device)


def test_read_converts_and_flags_rails(fake: FakeComedi) -> None:
    clock = Clock()
    rig = default_device("daq", now_ns=clock)
    rig.open()
    assert (rig.driver_name, rig.board_name) == ("adv_pci1710", "pci1711")
    fake.raws = [2048, 0, 4095, 3071]
    s = Sample()
    got = []
    for _ in range(4):
        rig.read(s)
        got.append((s.y_v, s.t_ns, s.seq, s.status))
    v = 20.0 / 4095
    assert got[0] == (pytest.approx(0.5 * v), 5_001_000, 0, STATUS_OK)
    assert got[1] == (-10.0, 10_001_000, 1, STATUS_INVALID)
    assert got[2] == (pytest.approx(10.0), 15_001_000, 2, STATUS_INVALID)
    assert got[3] == (pytest.approx(-10.0 + 3071 * v), 20_001_000, 3, STATUS_OK)
    assert rig.counters()["ai_reads"] == 4
    assert rig.counters()["ai_rail"] == 2
    # One preallocated c_uint, its byref built once: the same object on every call.
    assert len({id(r) for r in fake.refs}) == 1
    rig.close()


def test_read_uses_configured_range_and_aref(fake: FakeComedi) -> None:
    calls: list[tuple[int, int, int, int]] = []
    orig = fake.data_read

    def spy(dev: Any, sub: int, chan: int, rng: int, aref: int, ref: Any) -> int:
        calls.append((sub, chan, rng, aref))
        return orig(dev, sub, chan, rng, aref, ref)

    fake.data_read = spy  # type: ignore[method-assign]
    rig = default_device("daq", ai_channel=3, ai_range=1, aref="common")
    rig.open()
    fake.raws = [4094]
    s = Sample()
    rig.read(s)
    assert calls == [(0, 3, 1, 1)]
    assert s.y_v == pytest.approx(-5.0 + 4094 * 10.0 / 4095)
    assert s.status == STATUS_OK


def test_read_failure_raises_with_comedi_error(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.open()
    fake.fail_read = True
    s = Sample()
    with pytest.raises(HalReadError, match=os.strerror(errno.ETIME)) as exc_info:
        rig.read(s)
    assert exc_info.value.errno == errno.ETIME
    assert "/dev/comedi0" in str(exc_info.value)
    assert s.seq == -1  # nothing filled
    assert rig.counters()["read_errors"] == 1


def test_write_offset_clamp_and_counts(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.open()
    for u_v in (0.0, -3.0, 5.0, 7.0, -8.0):
        rig.write(u_v)
    assert fake.writes == [
        (1, 0, 1, 0, 2048),
        (1, 0, 1, 0, 819),
        (1, 0, 1, 0, 4095),
        (1, 0, 1, 0, 4095),  # 12 V clamped to 10 V
        (1, 0, 1, 0, 0),  # -3 V clamped to 0 V
    ]
    assert rig.last_raw_out == 0
    c = rig.counters()
    assert (c["ao_writes"], c["ao_clamped"]) == (5, 2)


def test_write_nan_refused_and_nothing_written(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.open()
    with pytest.raises(HalWriteError, match="nan"):
        rig.write(math.nan)
    assert fake.writes == []
    assert rig.counters()["write_errors"] == 1


def test_write_failure_raises_with_comedi_error(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.open()
    fake.fail_write = True
    with pytest.raises(HalWriteError, match=os.strerror(errno.EIO)) as exc_info:
        rig.write(0.0)
    assert exc_info.value.errno == errno.EIO


def test_not_open(fake: FakeComedi) -> None:
    rig = default_device("daq")
    with pytest.raises(HalReadError, match="not open"):
        rig.read(Sample())
    with pytest.raises(HalWriteError, match="not open"):
        rig.write(0.0)


def test_close_is_idempotent(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.close()
    rig.open()
    rig.open()  # already open: no second handle
    rig.close()
    rig.close()
    assert fake.closed == 1
    with pytest.raises(HalReadError):
        rig.read(Sample())


def test_context_manager(fake: FakeComedi) -> None:
    fake.raws = [100]
    with default_device("daq") as rig:
        s = Sample()
        rig.read(s)
        assert s.status == STATUS_OK
    assert fake.closed == 1


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"ao_range": 0}, r"ao_range=0.*0-10 V"),  # 0-5 V range cannot hold the 10 V clamp
        ({"aref": "diff"}, "supported: ground, common"),
        ({"ai_subdevice": 1}, "analog output, not analog input"),
        ({"ao_subdevice": 0}, "analog input, not analog output"),
        ({"ai_subdevice": 9}, "5 subdevices"),
        ({"ai_channel": 16}, "ai_channel=16"),
        ({"ao_channel": 2}, "ao_channel=2"),
        ({"ai_range": 5}, "ai_range=5"),
        ({"ao_range": 2}, "ao_range=2"),
    ],
)
def test_open_rejects_config_that_does_not_fit_the_card(
    fake: FakeComedi, kwargs: dict[str, Any], match: str
) -> None:
    rig = default_device("daq", **kwargs)
    with pytest.raises(HalOpenError, match=match):
        rig.open()
    assert fake.closed == 1  # the handle opened for the checks is released
    rig.close()
    assert fake.closed == 1


def test_0_to_5_v_output_range_with_fitting_limits(fake: FakeComedi) -> None:
    rig = default_device("daq", ao_range=0, ao_offset_v=2.0, ao_min_v=0.0, ao_max_v=5.0)
    rig.open()
    rig.write(0.5)
    assert fake.writes[-1][2:] == (0, 0, 2048)


@pytest.mark.parametrize(
    "kwargs",
    [{"aref": "floating"}, {"ai_channel": -1}, {"ao_range": 1.5}, {"ao_min_v": 10.0},
     {"ao_offset_v": math.nan}],
)
def test_constructor_rejects_bad_values(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValueError):
        default_device("daq", **kwargs)


# =========================================================================== real libcomedi


def test_missing_library_names_the_debian_package() -> None:
    rig = default_device("daq", library="libcomedi-does-not-exist.so.0")
    with pytest.raises(HalDependencyError, match="libcomedi0") as exc_info:
        rig.open()
    assert isinstance(exc_info.value, ImportError)
    assert isinstance(exc_info.value, HalError)
    rig.close()


def test_missing_library_default_search(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(daq.ctypes.util, "find_library", lambda name: None)
    monkeypatch.setattr(daq, "FALLBACK_SONAME", "libcomedi-bogus.so.0")
    pattern = r"libcomedi-bogus\.so\.0.*apt-get install libcomedi0"
    with pytest.raises(HalDependencyError, match=pattern):
        default_device("daq").open()


def test_library_without_comedi_symbols() -> None:
    libc = ctypes.util.find_library("c")
    if libc is None:
        pytest.skip("no libc found by ctypes.util.find_library")
    with pytest.raises(HalDependencyError, match=r"does not look like comedilib.*libcomedi0"):
        default_device("daq", library=libc).open()


@needs_libcomedi
@pytest.mark.skipif(os.path.exists("/dev/comedi0"), reason="hardware: a /dev/comedi0 is present here (this checks the path without a card)")
def test_open_without_card_names_device_and_driver() -> None:
    rig = default_device("daq")
    with pytest.raises(HalOpenError) as exc_info:
        rig.open()
    msg = str(exc_info.value)
    assert "/dev/comedi0" in msg
    assert os.strerror(errno.ENOENT) in msg  # comedi's error string
    assert "adv_pci1710" in msg
    assert "modprobe adv_pci1710" in msg
    assert "PCI-1711" in msg
    assert exc_info.value.errno == errno.ENOENT
    assert isinstance(exc_info.value, OSError)
    rig.close()
    rig.close()


@needs_libcomedi
def test_open_missing_node_names_that_node(tmp_path: Any) -> None:
    node = str(tmp_path / "comedi7")
    with pytest.raises(HalOpenError, match=re.escape(f"{node}: {os.strerror(errno.ENOENT)}")):
        default_device("daq", device=node).open()


@needs_libcomedi
def test_open_non_comedi_node() -> None:
    rig = default_device("daq", device="/dev/null")
    with pytest.raises(HalOpenError) as exc_info:
        rig.open()
    msg = str(exc_info.value)
    assert "/dev/null" in msg
    assert os.strerror(errno.ENOTTY) in msg
    assert "not a comedi device" in msg
    assert "adv_pci1710" in msg
    rig.close()


# =========================================================================== real card


@needs_libcomedi
@pytest.mark.skipif(not os.path.exists("/dev/comedi0"), reason=NO_CARD_REASON)
def test_real_card_read_write() -> None:  # pragma: no cover - needs the rig
    with default_device("daq") as rig:
        assert isinstance(rig, DaqRig)
        assert rig.ai_conversion is not None
        s = Sample()
        last_t_ns = -1
        for k in range(50):
            rig.read(s)
            assert s.seq == k
            assert s.t_ns > last_t_ns
            last_t_ns = s.t_ns
            assert s.status in (STATUS_OK, STATUS_INVALID)
            lo, hi = rig.ai_conversion.min_v, rig.ai_conversion.max_v
            assert lo - 1e-9 <= s.y_v <= hi + 1e-9
        rig.write(-3.0)  # the controller's lowest command: 2 V out with the +5 V offset
        c = rig.counters()
        assert (c["ao_writes"], c["ao_clamped"], c["read_errors"]) == (1, 0, 0)


def test_second_daemon_on_the_same_daq_card_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two DaqRig objects on one card (two fakes opening the same device node, as two
    processes would): the second open fails with "in use" and never writes; after the
    first closes, the card is free again."""
    first, second = FakeComedi(), FakeComedi()
    second.node_path = first.node_path
    fakes = iter([first, second, second])
    monkeypatch.setattr(daq, "_bind_comedi", lambda library: next(fakes))
    monkeypatch.setattr(daq, "start_deadman", NoDeadMan)
    a = default_device("daq")
    a.open()
    b = default_device("daq")
    with pytest.raises(HalOpenError, match="in use by another process"):
        b.open()
    assert second.writes == [] and second.closed == 1  # opened, refused, closed
    a.close()
    b.open()  # free again
    b.close()


# =========================================================================== heartbeat, gains


@pytest.mark.parametrize(("hz", "writes_per_toggle"), [(100.0, 1), (50.0, 2), (25.0, 4)])
def test_heartbeat_toggles_at_the_configured_rate(fake: FakeComedi, hz: float,
                                                  writes_per_toggle: int) -> None:
    """A cycle every 5 ms (the fake clock): the line starts low at open, then toggles once
    every half period of heartbeat_hz, one DIO write per toggle and none in between."""
    rig = default_device("daq", heartbeat_channel=2, heartbeat_hz=hz, now_ns=Clock())
    rig.open()
    assert fake.dio == [(3, 2, 0)]
    s = Sample()
    toggled_at = []
    for k in range(40):
        rig.read(s)
        before = len(fake.dio)
        rig.write(1.0)
        if len(fake.dio) > before:
            toggled_at.append(k)
    assert toggled_at == list(range(0, 40, writes_per_toggle))
    assert [bit for _, _, bit in fake.dio[1:]] == [1, 0] * (len(toggled_at) // 2)
    assert rig.counters()["heartbeat_toggles"] == len(toggled_at)
    assert len(fake.writes) == 40  # every cycle still writes the coil once


def test_no_heartbeat_line_by_default(fake: FakeComedi) -> None:
    rig = default_device("daq")
    rig.open()
    rig.read(Sample())
    rig.write(0.0)
    assert fake.dio == [] and rig.counters()["heartbeat_toggles"] == 0


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"heartbeat_channel": 0, "heartbeat_subdevice": 1}, "analog output, not digital output"),
    ({"heartbeat_channel": 0, "heartbeat_subdevice": 7}, "absent, not digital output"),
    ({"heartbeat_channel": 16}, "heartbeat_channel=16, the subdevice has 16"),
])
def test_a_heartbeat_line_that_is_no_digital_output_is_refused_at_open(
        fake: FakeComedi, kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(HalOpenError, match=match):
        default_device("daq", **kwargs).open()
    assert fake.closed == 1 and fake.writes == []


def test_gain_sign_and_offset_of_y_and_u(fake: FakeComedi) -> None:
    """An inverting sensor stage (ai_gain -2, +1 V) and an output at half gain."""
    rig = default_device("daq", ai_gain=-2.0, ai_offset_v=1.0, ao_gain=0.5, ao_offset_v=4.0)
    rig.open()
    fake.raws = [3071]
    s = Sample()
    rig.read(s)
    assert s.y_v == pytest.approx(-2.0 * (-10.0 + 3071 * 20.0 / 4095) + 1.0)
    rig.write(-3.0)  # 0.5 * -3 + 4 = 2.5 V on 0..10 V
    rig.write(5.0)  # 6.5 V
    assert [w[-1] for w in fake.writes] == [LinearConversion(0, 10, 4095).to_raw(2.5),
                                            LinearConversion(0, 10, 4095).to_raw(6.5)]


def test_a_cycle_with_heartbeat_and_dead_man_keeps_no_memory(fake: FakeComedi) -> None:
    """read + write with the heartbeat toggling and the dead-man's page stored: nothing
    kept per cycle (the fake's own call logs switched off)."""
    from tests.conftest import kept_bytes

    rig = default_device("daq", heartbeat_channel=0, deadman_s=0.05, now_ns=Clock())
    rig.open()
    fake.data_write = lambda *a: 1  # type: ignore[method-assign]
    fake.dio_write = lambda *a: 1  # type: ignore[method-assign]
    fake.data_read = lambda dev, sub, chan, rng, aref, ref: 1  # type: ignore[method-assign]
    s = Sample()

    def cycle() -> None:
        rig.read(s)
        rig.write(0.5)

    for _ in range(100):  # warm: every int and attribute in place
        cycle()
    assert kept_bytes(cycle, 2000) < 2000  # not one byte per cycle
    assert rig.counters()["heartbeat_toggles"] > 1000

def test_a_tripped_dead_man_refuses_every_write(fake: FakeComedi) -> None:
    rig = default_device("daq", deadman_s=0.05)
    rig.open()
    dm = rig._deadman
    assert isinstance(dm, NoDeadMan)
    assert dm.kwargs["safe_raw"] == 819 and dm.kwargs["safe_u_v"] == -3.0  # u = -3 V: 2 V
    rig.read(Sample())
    rig.write(0.0)
    assert dm.beat.writes == 1 and dm.beat.last_ns == rig._t_read_ns > 0
    dm.beat.tripped = 1
    with pytest.raises(HalWriteError, match="dead-man tripped"):
        rig.write(0.0)
    assert len(fake.writes) == 1 and rig.counters()["write_errors"] == 1
    rig.close()
    assert dm.closed == 1


# ------------------------------------------- the dead-man process against the fake card

FAKE_NODE_ENV = "MAGLEV_RT_FAKE_COMEDI_NODE"
DEADMAN_S = 0.05
SAFE_CODE = 819  # u = -3 V: 2.0 V on the 0-10 V range
FLYING_CODE = LinearConversion(0.0, 10.0, MAXDATA_12BIT).to_raw(2.0 + 5.0)


def _install_shared_fake() -> FakeComedi:
    """In a child process: the fake card on the test's node file, for the backend and for
    the dead-man it starts (a child process too)."""
    f = FakeComedi(Path(os.environ[FAKE_NODE_ENV]))
    daq._bind_comedi = lambda library: f  # type: ignore[assignment]
    daq_deadman.COMMAND = [sys.executable, "-c",
                           "from tests.test_daq import fake_deadman_main; fake_deadman_main()"]
    return f


def fake_deadman_main() -> None:
    """``python -m hal.daq_deadman`` on the fake card."""
    _install_shared_fake()
    sys.exit(daq_deadman.main(sys.argv[1:]))


def fake_daemon_main() -> None:
    """A daemon's loop on the fake card: read, write u = 2 V, every 5 ms; a refused write
    ends it with exit 4 (as a fault would)."""
    _install_shared_fake()
    rig = default_device("daq", deadman_s=DEADMAN_S)
    rig.open()
    s = Sample()
    try:
        while True:
            rig.read(s)
            rig.write(2.0)
            if rig.counters()["ao_writes"] == 1:
                print("flying", flush=True)
            time.sleep(0.005)
    except HalWriteError as e:
        print(f"refused: {e}", flush=True)
        sys.exit(4)


@pytest.fixture
def flying(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], Path]]:
    """A daemon on the fake card in another process, flying (u = 2 V out), with its
    dead-man; its stderr is also the dead-man's."""
    node = tmp_path / "comedi0"
    node.write_bytes(bytes(16))
    p = subprocess.Popen([sys.executable, "-c",
                          "from tests.test_daq import fake_daemon_main; fake_daemon_main()"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, FAKE_NODE_ENV: str(node)})
    try:
        assert p.stdout is not None
        ready, _, _ = select.select([p.stdout], [], [], 30.0)
        assert ready and p.stdout.readline() == "flying\n", p.communicate()
        assert ao_code(node) == FLYING_CODE
        yield p, node
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGCONT)
            p.kill()
        p.communicate(timeout=10)


def _until_safe(node: Path) -> None:
    t_end = time.monotonic() + 5.0
    while ao_code(node) != SAFE_CODE:
        assert time.monotonic() < t_end, f"the output stayed at code {ao_code(node)}"
        time.sleep(0.002)


def _report(p: subprocess.Popen[str]) -> tuple[str, float]:
    """The dead-man's trip line and its time since the daemon's last write, ms."""
    assert p.stderr is not None
    ready, _, _ = select.select([p.stderr], [], [], 5.0)
    assert ready, "the dead-man reported nothing"
    line = p.stderr.readline()
    m = re.search(r"([\d.]+) ms since its last write|for ([\d.]+) ms", line)
    assert m and "driven to the safe value -3 V (code 819)" in line, line
    return line, float(m[1] or m[2])


#: The documented time (docs/daq-wiring.md, "Dead-man"): the safe value at most deadman_s
#: plus two polls (deadman_s / 5 each) after the daemon's last write.
DOCUMENTED_MS = DEADMAN_S * 1e3 * (1 + 2 / daq_deadman.POLLS_PER_DEADMAN)


def test_sigkilled_daemon_leaves_the_coil_at_the_safe_value_within_the_deadman_time(
        flying: tuple[subprocess.Popen[str], Path]) -> None:
    p, node = flying
    t_kill = time.monotonic()
    p.kill()
    p.wait(timeout=10)
    _until_safe(node)
    t_safe = time.monotonic()
    line, since_ms = _report(p)
    assert "died" in line, line
    assert since_ms <= DOCUMENTED_MS, line
    assert t_safe - t_kill < 1.0
    time.sleep(0.05)
    assert ao_code(node) == SAFE_CODE  # and it stays there (the dead-man has exited)


def test_sigstopped_daemon_leaves_the_coil_at_the_safe_value_within_the_deadman_time(
        flying: tuple[subprocess.Popen[str], Path]) -> None:
    """SIGSTOP (a hang): the dead-man trips after deadman_s; resumed, the daemon's next
    write is refused (it faults, exit 4) and the output stays at the safe value."""
    p, node = flying
    p.send_signal(signal.SIGSTOP)
    _until_safe(node)
    line, since_ms = _report(p)
    assert "stopped or hung" in line, line
    assert DEADMAN_S * 1e3 < since_ms <= DOCUMENTED_MS, line
    time.sleep(0.2)
    p.send_signal(signal.SIGCONT)
    out, _ = p.communicate(timeout=10)
    assert p.returncode == 4 and "refused:" in out and "dead-man tripped" in out, out
    assert ao_code(node) == SAFE_CODE


def test_a_clean_close_ends_the_dead_man_without_writing(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The real dead-man process (on the fake card's file): a closed card is left as the
    supervisor left it; the process is gone after close()."""
    node = tmp_path / "comedi0"
    node.write_bytes(bytes(16))
    monkeypatch.setenv(FAKE_NODE_ENV, str(node))
    f = FakeComedi(node)
    monkeypatch.setattr(daq, "_bind_comedi", lambda library: f)
    monkeypatch.setattr(daq_deadman, "COMMAND", [
        sys.executable, "-c", "from tests.test_daq import fake_deadman_main; fake_deadman_main()"])
    rig = default_device("daq", deadman_s=DEADMAN_S)
    rig.open()
    proc = rig._deadman.proc
    rig.read(Sample())
    rig.write(2.0)
    time.sleep(3 * DEADMAN_S)  # a pause longer than deadman_s, but the daemon is alive...
    assert ao_code(node) == SAFE_CODE  # ...and silent: tripped
    with pytest.raises(HalWriteError, match="dead-man tripped"):
        rig.write(2.0)
    assert rig.counters()["deadman_trips"] >= 1
    rig.close()
    assert proc.returncode == 0
    node.write_bytes(bytes(16))
    rig.open()
    rig.read(Sample())
    rig.write(2.0)
    assert rig.counters()["deadman_trips"] == 0
    rig.close()  # at once: no trip, nothing written after the daemon's own write
    time.sleep(2 * DEADMAN_S)
    assert ao_code(node) == FLYING_CODE


def test_a_dead_man_that_does_not_start_refuses_the_open(
        monkeypatch: pytest.MonkeyPatch) -> None:
    f = FakeComedi()
    monkeypatch.setattr(daq, "_bind_comedi", lambda library: f)
    monkeypatch.setattr(daq_deadman, "COMMAND", [sys.executable, "-c", "raise SystemExit(1)"])
    with pytest.raises(HalOpenError, match=r"dead-man process did not start \(exit 1"):
        default_device("daq", deadman_s=DEADMAN_S).open()
    assert f.closed == 1 and f.writes == []


# =========================================================================== calibrate

RIG_TOML = ('# my rig\n[hal]\nbackend = "daq"\n\n[hal.daq]\n# the card at hand\n'
            'device = "/dev/comedi0"\nai_gain = 1.0\n\n[safety]\nsafe_u_v = -3.0\n')


def calibrate(*args: str, stdin: Any = subprocess.DEVNULL) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "maglev_rt.cli", "calibrate", *args],
                          cwd=ROOT, stdin=stdin, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize(("u_points", "ao_gain", "ao_offset_v"), [
    ("2.0:-3.0,10.0:5.0", 1.0, 5.0),  # the published model: card = u + 5 V
    ("8:-3,0:5", -1.0, 5.0),  # an inverting driver input: card = 5 V - u
])
def test_calibrate_arithmetic_and_its_keys_read_back_by_the_config_loader(
        tmp_path: Path, u_points: str, ao_gain: float, ao_offset_v: float) -> None:
    from maglev_rt.config import load_config

    cfg = tmp_path / "rig.toml"
    cfg.write_text(RIG_TOML)
    r = calibrate(str(cfg), "--y-points", "0.52:0.50,3.96:4.00", "--u-points", u_points)
    assert r.returncode == 0, r.stderr
    gain = (4.00 - 0.50) / (3.96 - 0.52)
    d = load_config(cfg).hal.daq
    assert d.ai_gain == pytest.approx(gain, abs=1e-6)
    assert d.ai_offset_v == pytest.approx(0.50 - gain * 0.52, abs=1e-6)
    assert (d.ao_gain, d.ao_offset_v) == (ao_gain, ao_offset_v)
    # both points land where they were measured
    assert d.ai_gain * 3.96 + d.ai_offset_v == pytest.approx(4.00, abs=1e-5)
    assert f"ai_gain = {d.ai_gain!r}" in r.stdout and "rig.toml.bak" in r.stdout
    assert (tmp_path / "rig.toml.bak").read_text() == RIG_TOML  # in place, with a backup
    text = cfg.read_text()
    assert "# the card at hand" in text and text.count("ai_gain") == 1  # replaced, kept
    # the loop's device takes them (session.device_options)
    rig = default_device("daq", **{k: getattr(d, k) for k in
                                   ("ai_gain", "ai_offset_v", "ao_gain", "ao_offset_v")})
    assert rig.ai_gain == d.ai_gain


def test_calibrate_into_a_copy_and_into_a_file_without_the_table(tmp_path: Path) -> None:
    from maglev_rt.config import load_config

    src, copy = tmp_path / "rig.toml", tmp_path / "calibrated.toml"
    src.write_text('[hal]\nbackend = "daq"\n')
    r = calibrate(str(src), "--u-points", "2:-3,10:5", "--out", str(copy))
    assert r.returncode == 0, r.stderr
    assert src.read_text() == '[hal]\nbackend = "daq"\n' and not (tmp_path / "rig.toml.bak").exists()
    d = load_config(copy).hal.daq
    assert (d.ao_gain, d.ao_offset_v, d.ai_gain) == (1.0, 5.0, 1.0)  # y left as it was


def test_calibrate_bad_input_exits_2_with_every_problem(tmp_path: Path) -> None:
    cfg = tmp_path / "rig.toml"
    cfg.write_text(RIG_TOML)
    r = calibrate(str(cfg), "--y-points", "1:1,1.05:2", "--u-points", "2:x,3")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.splitlines()
    assert len(lines) == 2, r.stderr
    assert "--y-points" in lines[0] and "must differ by >= 0.1 V" in lines[0]
    assert "--u-points" in lines[1] and "'2:x' is not CARD_V:TRUE_V" in lines[1]
    # a line that maps the driver's range outside the card's is refused by the loader's rule
    r = calibrate(str(cfg), "--u-points", "2:-3,-10:5", "--y-points", "1:1")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "1 point(s), two are needed" in r.stderr
    assert "hal.daq.ao_offset_v = -2.5" in r.stderr and "outside the card's" in r.stderr
    r = calibrate(str(cfg))  # no points, and no terminal to ask on
    assert r.returncode == 2 and "give --y-points and/or --u-points" in r.stderr
    assert cfg.read_text() == RIG_TOML and not (tmp_path / "rig.toml.bak").exists()


def test_calibrate_asks_for_the_points_on_a_terminal(tmp_path: Path) -> None:
    from maglev_rt.config import load_config

    cfg = tmp_path / "rig.toml"
    cfg.write_text(RIG_TOML)
    master, slave = os.openpty()
    try:
        os.write(master, b"0.5\n0.5\n4.5\n4.0\n\n")  # y's two points, then Enter: u as it is
        r = calibrate(str(cfg), stdin=slave)
    finally:
        os.close(master)
        os.close(slave)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Sensor y: put the sphere" in r.stdout and "measured sensor y" in r.stdout
    d = load_config(cfg).hal.daq
    assert d.ai_gain == pytest.approx(3.5 / 4.0) and d.ao_gain == 1.0
