"""hal.can: the DBC against the hard-coded layouts, the codec under bad input, CanRig on
python-can's virtual bus with the emulator in a thread."""

from __future__ import annotations

import itertools
import random
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import can as hcan
from hal import protocol as proto
from hal.base import (
    STATUS_OK,
    STATUS_STALE,
    HalDependencyError,
    HalError,
    HalOpenError,
    HalReadError,
    HalWriteError,
    Sample,
)
from hal.can import CanCodec, CanRig
from hal.emulator import EmulatorOptions, EmulatorThread
from tests.conftest import default_device


def _cantools() -> Any:
    return pytest.importorskip(
        "cantools", reason="cantools reads the DBC (pip install cantools; a dev dependency)"
    )


DBC = Path(__file__).resolve().parents[1] / "docs" / "maglev.dbc"
_channels = itertools.count()


def fresh_channel() -> str:
    return f"maglev-test-{next(_channels)}-{random.getrandbits(32):x}"


# ----------------------------------------------------------------------------- DBC


_CONFIG_SIGNALS = (
    ("WatchdogMs", 0, 16, False, 1.0),
    ("Flags", 16, 8, False, 1.0),
    ("Reserved", 24, 16, False, 1.0),
    ("Seq", 40, 16, False, 1.0),
    ("Crc", 56, 8, False, 1.0),
)

#: Each frame as the DBC describes it (hal.can hard-codes it as a struct): name -> (ID
#: offset in the node's block, DLC, signals); a signal is (name, start bit
#: (little-endian/Intel numbering), length in bits, signed, scale).
DBC_LAYOUT: dict[str, tuple[int, int, tuple[tuple[str, int, int, bool, float], ...]]] = {
    "RigSample": (0, hcan.DLC, (
        ("SensorVoltage", 0, 16, True, proto.VOLT_LSB_V),
        ("CoilVoltageApplied", 16, 16, True, proto.VOLT_LSB_V),
        ("Armed", 32, 1, False, 1.0),
        ("WatchdogTripped", 33, 1, False, 1.0),
        ("SensorFault", 34, 1, False, 1.0),
        ("Seq", 40, 16, False, 1.0),
        ("Crc", 56, 8, False, 1.0),
    )),
    "HostCommand": (1, hcan.DLC, (
        ("CoilVoltage", 0, 16, True, proto.VOLT_LSB_V),
        ("Arm", 16, 1, False, 1.0),
        ("ClearWatchdog", 17, 1, False, 1.0),
        ("SampleSeq", 24, 16, False, 1.0),
        ("Seq", 40, 16, False, 1.0),
        ("Crc", 56, 8, False, 1.0),
    )),
    "RigStatus": (4, hcan.DLC, (
        ("FwMajor", 0, 8, False, 1.0),
        ("FwMinor", 8, 8, False, 1.0),
        ("Armed", 16, 1, False, 1.0),
        ("WatchdogTripped", 17, 1, False, 1.0),
        ("SensorFault", 18, 1, False, 1.0),
        ("ProtocolVersion", 24, 8, False, 1.0),
        ("WatchdogTrips", 32, 8, False, 1.0),
        ("FramesBad", 40, 8, False, 1.0),
        ("Counter", 48, 8, False, 1.0),
        ("Crc", 56, 8, False, 1.0),
    )),
    "HostConfig": (2, hcan.DLC, _CONFIG_SIGNALS),
    "RigConfig": (3, hcan.DLC, _CONFIG_SIGNALS),
    "RigTiming": (5, hcan.DLC, (
        ("SampleToCommandUs", 0, 16, False, 1.0),
        ("SampleAgeUs", 16, 16, False, 1.0),
        ("AnswersDuplicate", 32, 8, False, 1.0),
        ("AnswersStale", 40, 8, False, 1.0),
        ("AnswersReordered", 48, 8, False, 1.0),
        ("Crc", 56, 8, False, 1.0),
    )),
}


@pytest.fixture(scope="module")
def db() -> Any:
    return _cantools().database.load_file(str(DBC))


def test_dbc_matches_hard_coded_layout(db: Any) -> None:
    messages = {m.name: m for m in db.messages}
    assert set(messages) == set(DBC_LAYOUT)
    node1 = CanCodec(1)
    ids = {"RigSample": node1.sample_id, "HostCommand": node1.command_id,
           "HostConfig": node1.config_id, "RigConfig": node1.config_ack_id,
           "RigStatus": node1.status_id, "RigTiming": node1.timing_id}
    for name, (offset, dlc, signals) in DBC_LAYOUT.items():
        m = messages[name]
        assert m.frame_id == hcan.ID_BASE + offset == ids[name], f"{name}: node 1's ID"
        assert not m.is_extended_frame
        assert m.length == dlc
        got = [(s.name, s.start, s.length, s.is_signed, float(s.scale)) for s in m.signals]
        assert sorted(got) == sorted(signals), name
        assert all(s.byte_order == "little_endian" and s.offset == 0 for s in m.signals)
        assert (m.senders == ["RIG"]) == name.startswith("Rig"), name


def test_dbc_is_complete(db: Any) -> None:
    """What a CAN engineer expects of the DBC: BusType, a comment on every message and
    signal (flags and reserved fields included), value tables for the flags, the
    ClearWatchdog bit and the protocol version, and GenMsgSendType/GenMsgCycleTime."""
    assert db.dbc.attributes["BusType"].value == "CAN"
    assert db.version == f"maglev_rt protocol {proto.PROTOCOL_VERSION}"
    cyclic = {"RigSample": 5, "HostCommand": 5, "RigStatus": 100, "RigTiming": 100}
    for m in db.messages:
        assert m.comment, m.name
        for sig in m.signals:
            assert sig.comment, f"{m.name}.{sig.name} has no comment"
        assert m.send_type in ("Cyclic", "Spontaneous", "CyclicAndSpontaneous"), m.name
        assert m.cycle_time == cyclic.get(m.name), m.name
        assert (m.send_type == "Spontaneous") == (m.name not in cyclic), m.name
    for name in ("RigSample", "RigStatus"):
        m = db.get_message_by_name(name)
        for flag in ("Armed", "WatchdogTripped", "SensorFault"):
            assert set(m.get_signal_by_name(flag).choices) == {0, 1}, f"{name}.{flag}"
    cmd = db.get_message_by_name("HostCommand")
    assert {k: str(v) for k, v in cmd.get_signal_by_name("ClearWatchdog").choices.items()} == {
        0: "Keep", 1: "Clear"}
    assert set(cmd.get_signal_by_name("Arm").choices) == {0, 1}
    version = db.get_message_by_name("RigStatus").get_signal_by_name("ProtocolVersion")
    assert list(version.choices) == [proto.PROTOCOL_VERSION]
    assert version.minimum == version.maximum == proto.PROTOCOL_VERSION
    for name in ("HostConfig", "RigConfig"):
        m = db.get_message_by_name(name)
        for field in ("Flags", "Reserved"):
            assert "eserved" in m.get_signal_by_name(field).comment
    for name, bits in (("RigSample", "35..39"), ("HostCommand", "18..23"),
                       ("RigStatus", "19..23")):
        assert f"Bits {bits} are reserved" in db.get_message_by_name(name).comment


def test_the_document_counts_the_dbc_messages(db: Any) -> None:
    doc = (Path(__file__).resolve().parents[1] / "docs" / "serial-protocol.md").read_text()
    words = {4: "four", 5: "five", 6: "six", 7: "seven"}
    assert f"defines these {words[len(db.messages)]} messages" in doc


def test_no_id_of_any_node_collides_with_canopen() -> None:
    """Every ID of every node is outside CANopen's predefined connection set (for any
    CANopen node 1..127) and CiA 301's restricted IDs; the nodes' blocks do not overlap."""
    for lo, hi in ((0x181, 0x1FF), (0x581, 0x5FF), (0x601, 0x67F), (0x701, 0x77F)):
        assert hcan.canopen_collision(lo) and hcan.canopen_collision(hi)
    assert hcan.canopen_collision(0x800) and hcan.canopen_collision(-1)
    seen: set[int] = set()
    for node in hcan.NODE_ID_RANGE:
        c = CanCodec(node)
        ids = {c.sample_id, c.command_id, c.config_id, c.config_ack_id, c.status_id,
               c.timing_id}
        assert len(ids) == 6 and not ids & seen
        seen |= ids
        assert not any(hcan.canopen_collision(i) for i in ids), hex(min(ids))
    assert min(seen) == 0x680 and max(seen) < 0x6E0
    with pytest.raises(ValueError, match="CANopen"):
        CanCodec(hcan.NODE_ID_RANGE.stop)


def test_struct_layouts_are_8_bytes() -> None:
    assert hcan.SAMPLE_FRAME.size == hcan.COMMAND_FRAME.size == hcan.STATUS_FRAME.size == 8
    assert hcan.CONFIG_FRAME.size == hcan.TIMING_FRAME.size == 8


@settings(max_examples=60)
@given(seq=st.integers(0, 65535), y=st.integers(-20000, 20000), u=st.integers(-20000, 20000),
       flags=st.integers(0, 7))
def test_sample_encoding_agrees_with_cantools(seq: int, y: int, u: int, flags: int) -> None:
    dbm = _cantools().database.load_file(str(DBC)).get_message_by_name("RigSample")
    codec = CanCodec(1)
    data = codec.encode_sample(seq, y * proto.VOLT_LSB_V, u * proto.VOLT_LSB_V, flags)
    d = dbm.decode(data, decode_choices=False)
    assert d["SensorVoltage"] == pytest.approx(y * proto.VOLT_LSB_V)
    assert d["CoilVoltageApplied"] == pytest.approx(u * proto.VOLT_LSB_V)
    assert (d["Armed"], d["WatchdogTripped"], d["SensorFault"]) == (
        flags & 1, (flags >> 1) & 1, (flags >> 2) & 1)
    assert d["Seq"] == seq and d["Crc"] == data[7]
    # And the other way: a frame built by cantools (with our CRC) decodes to the same.
    d2 = dict(d)
    built = bytearray(dbm.encode(d2, scaling=True, strict=False))
    built[7] = codec.crc(codec.sample_id, built)
    assert codec.decode(codec.sample_id, bytes(built)) == proto.SampleMsg(
        seq, 0, y * proto.VOLT_LSB_V, u * proto.VOLT_LSB_V, flags)


@settings(max_examples=60)
@given(seq=st.integers(0, 2**32 - 1), sample_seq=st.integers(0, 2**32 - 1),
       u=st.integers(-20000, 20000), flags=st.integers(0, 3))
def test_command_agrees_with_cantools_including_its_sample_seq(
        seq: int, sample_seq: int, u: int, flags: int) -> None:
    dbm = _cantools().database.load_file(str(DBC)).get_message_by_name("HostCommand")
    codec = CanCodec(1)
    data = codec.encode_command(seq, u * proto.VOLT_LSB_V, flags, sample_seq)
    cmd = dbm.decode(data, decode_choices=False)
    assert cmd["CoilVoltage"] == pytest.approx(u * proto.VOLT_LSB_V)
    assert (cmd["Arm"], cmd["ClearWatchdog"]) == (flags & 1, flags >> 1)
    assert (cmd["SampleSeq"], cmd["Seq"], cmd["Crc"]) == (sample_seq % 65536, seq % 65536,
                                                          data[7])
    built = bytearray(dbm.encode(dict(cmd), scaling=True, strict=False))
    built[7] = codec.crc(codec.command_id, built)
    assert codec.decode(codec.command_id, bytes(built)) == proto.CommandMsg(
        seq % 65536, u * proto.VOLT_LSB_V, flags, sample_seq % 65536)


def test_status_timing_and_config_agree_with_cantools(db: Any) -> None:
    codec = CanCodec(1)
    st_msg = proto.StatusMsg(300, 0, 2, 7, proto.FLAG_WATCHDOG, 0, 258, 0, 513, 0,
                             70000, 1234, 257, 2, 3)
    s = db.get_message_by_name("RigStatus").decode(
        codec.encode_status(st_msg), decode_choices=False)
    assert (s["FwMajor"], s["FwMinor"], s["WatchdogTripped"], s["ProtocolVersion"]) == (
        2, 7, 1, proto.PROTOCOL_VERSION)
    assert (s["WatchdogTrips"], s["FramesBad"], s["Counter"]) == (2, 1, 300 % 256)
    data = codec.encode_timing(st_msg)
    t = db.get_message_by_name("RigTiming").decode(data, decode_choices=False)
    assert (t["SampleToCommandUs"], t["SampleAgeUs"], t["AnswersDuplicate"],
            t["AnswersStale"], t["AnswersReordered"], t["Crc"]) == (65535, 1234, 1, 2, 3,
                                                                    data[7])
    assert codec.decode(codec.timing_id, data) == proto.TimingMsg(65535, 1234, 1, 2, 3)
    for name, ack in (("HostConfig", False), ("RigConfig", True)):
        data = codec.encode_config(70001, 50, ack=ack)
        c = db.get_message_by_name(name).decode(data, decode_choices=False)
        assert (c["WatchdogMs"], c["Flags"], c["Reserved"], c["Seq"]) == (50, 0, 0, 70001 % 65536)


# ----------------------------------------------------------------------------- codec


def test_codec_ids_and_round_trips() -> None:
    c = CanCodec(5)
    assert (c.sample_id, c.command_id, c.config_id, c.config_ack_id, c.status_id,
            c.timing_id) == (0x6A0, 0x6A1, 0x6A2, 0x6A3, 0x6A4, 0x6A5)
    assert c.decode(c.sample_id, c.encode_sample(9, 1.0, -3.0, 1)) == proto.SampleMsg(
        9, 0, 1.0, -3.0, 1)
    assert c.decode(c.command_id, c.encode_command(9, 4.5, 1, 8)) == proto.CommandMsg(
        9, 4.5, 1, 8)
    st_msg = c.decode(c.status_id, c.encode_status(
        proto.StatusMsg(4, 0, 1, 0, 2, 0, 1, 0, 3, 0)))
    assert st_msg == proto.StatusMsg(4, 0, 1, 0, 2, 0, 1, 0, 3, 0)
    assert c.frames_ok == 3 and c.frames_bad == 0
    with pytest.raises(ValueError):
        CanCodec(0)
    with pytest.raises(ValueError):
        CanCodec(13)


def test_crc_covers_the_identifier() -> None:
    a, b = CanCodec(1), CanCodec(2)
    data = a.encode_sample(1, 0.0, 0.0, 0)
    assert b.decode(b.sample_id, data) is None  # node 1's frame replayed as node 2's
    assert b.rejected["bad_crc"] == 1


def test_each_can_rejection_reason() -> None:
    c = CanCodec(1)
    good = bytearray(c.encode_sample(1, 0.0, 0.0, 0))
    assert c.decode(0x123, good) is None and c.ignored == 1
    assert c.decode(c.sample_id, good, is_remote_frame=True) is None
    assert c.decode(c.sample_id, good, is_extended_id=True) is None
    assert c.decode(c.sample_id, good[:7]) is None
    bad = bytearray(good)
    bad[0] ^= 1
    assert c.decode(c.sample_id, bad) is None

    def sealed(fmt_id: int, body: bytes) -> bytes:
        buf = bytearray(body)
        buf[7] = c.crc(fmt_id, buf)
        return bytes(buf)

    big = sealed(c.sample_id, hcan.SAMPLE_FRAME.pack(20001, 0, 0, 1, 0))
    assert c.decode(c.sample_id, big) is None
    reserved = sealed(c.command_id, hcan.COMMAND_FRAME.pack(0, 0x05, 5, 1, 0))
    assert c.decode(c.command_id, reserved) is None
    version = sealed(c.status_id, hcan.STATUS_FRAME.pack(1, 0, 0, 1, 0, 0, 0, 0))
    assert c.decode(c.status_id, version) is None and c.other_version == 1
    assert c.rejected == {"bad_frame": 2, "bad_length": 1, "bad_crc": 1, "bad_version": 1,
                          "bad_field": 2}


def assert_valid(m: proto.Message) -> None:
    if isinstance(m, proto.SampleMsg):
        assert abs(m.y_v) <= proto.VOLT_MAX_V and abs(m.u_applied_v) <= proto.VOLT_MAX_V
        assert not m.flags & ~proto.RIG_FLAGS_MASK
    elif isinstance(m, proto.CommandMsg):
        assert abs(m.u_v) <= proto.VOLT_MAX_V and not m.flags & ~proto.CMD_FLAGS_MASK
    else:
        assert not m.flags & ~proto.RIG_FLAGS_MASK


frames = st.lists(
    st.tuples(
        st.one_of(st.sampled_from([0x680, 0x681, 0x682, 0x683, 0x684, 0x685]),
                  st.integers(0, 0x7FF)),
        st.binary(max_size=8), st.booleans(), st.booleans(),
    ),
    max_size=40,
)


@settings(max_examples=300)
@given(frames)
def test_random_frames_never_raise_and_are_all_accounted(
    fr: list[tuple[int, bytes, bool, bool]]
) -> None:
    c = CanCodec(1)
    out = []
    for arb, data, ext, rtr in fr:
        m = c.decode(arb, data, is_extended_id=ext, is_remote_frame=rtr)
        if m is not None:
            assert_valid(m)
            out.append(m)
    assert c.frames_ok == len(out)
    assert c.frames_ok + c.frames_bad + c.ignored == len(fr)


@settings(max_examples=300)
@given(seed=st.integers(0, 2**31), pos=st.integers(0, 7), xor=st.integers(1, 255),
       kind=st.sampled_from(["sample", "command", "status", "timing"]))
def test_any_single_byte_error_is_rejected(seed: int, pos: int, xor: int, kind: str) -> None:
    rng = random.Random(seed)
    c = CanCodec(1)
    if kind == "sample":
        arb, data = c.sample_id, c.encode_sample(
            rng.getrandbits(16), rng.randint(-20000, 20000) * proto.VOLT_LSB_V, 0.0,
            rng.randint(0, 7))
    elif kind == "command":
        arb, data = c.command_id, c.encode_command(rng.getrandbits(16), 1.0, rng.randint(0, 3),
                                                   rng.getrandbits(16))
    elif kind == "timing":
        arb, data = c.timing_id, c.encode_timing(proto.TimingMsg(
            rng.getrandbits(16), rng.getrandbits(16), 1, 2, 3))
    else:
        arb, data = c.status_id, c.encode_status(
            proto.StatusMsg(rng.getrandbits(8), 0, 1, 0, 0, 0, 0, 0, 0, 0))
    bad = bytearray(data)
    bad[pos] ^= xor
    assert c.decode(arb, bytes(bad)) is None  # CRC-8 detects every burst of <= 8 bits
    assert c.rejected["bad_crc"] == 1


def test_bench_runs() -> None:
    from tools import bench_can

    res = bench_can.bench(200)
    assert set(res) >= {"can encode HostCommand", "can decode RigSample"}
    assert all(med > 0 and p99 >= med for med, p99 in res.values())
    assert bench_can.main(["--n", "50"]) == 0


# ----------------------------------------------------------------------------- CanRig


@pytest.fixture
def emu() -> Iterator[tuple[EmulatorThread, str]]:
    ch = fresh_channel()
    e = EmulatorThread(EmulatorOptions(watchdog_s=0.1), transport="can", can_interface="virtual",
                       can_channel=ch).start()
    yield e, ch
    e.stop()


def read_ok(rig: CanRig, s: Sample, timeout_s: float = 2.0) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        rig.read(s)
        if s.status == STATUS_OK:
            return
    raise AssertionError("no sample within timeout")


def test_canrig_with_emulator_streams_applies_and_watchdog(
    emu: tuple[EmulatorThread, str]
) -> None:
    e, ch = emu
    rig = default_device("can", "virtual", ch, read_timeout_s=0.02)
    rig.open()
    try:
        s = Sample()
        read_ok(rig, s)
        first = s.seq
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            rig.read(s)
            rig.write(1.0)
        assert s.seq > first
        assert rig.u_applied_v == pytest.approx(1.0, abs=1e-3)
        assert rig.rig_flags & proto.FLAG_ARMED and not rig.watchdog_tripped
        # Stop commanding: the rig drives the coil to -3 V by itself and latches the trip.
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            rig.read(s)
            time.sleep(0.005)
        assert rig.watchdog_tripped
        assert rig.u_applied_v == pytest.approx(proto.SAFE_U_V)
        assert rig.last_status is not None and rig.last_status.watchdog_trips == 1
        # Commands without re-arming are ignored; after rearm() they apply again.
        for _ in range(5):
            rig.write(0.5)
            rig.read(s)
        assert rig.watchdog_tripped
        rig.rearm()
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            rig.write(0.5)
            rig.read(s)
        assert not rig.watchdog_tripped and rig.u_applied_v == pytest.approx(0.5, abs=1e-3)
        c = rig.counters()
        assert c["frames_ok"] > 0 and c["commands_sent"] > 0 and c["samples"] > 0
        # the rig paired the commands with the samples they named (RigTiming)
        p = e.firmware.pairing if e.firmware is not None else None
        assert p is not None and p.paired > 10
        assert 0 < c["rig_s2c_us"] < 65535 and c["rig_sample_age_us"] >= c["rig_s2c_us"]
        assert c["rig_answers_duplicate"] >= 0 and c["answers_repeated"] >= 0
    finally:
        rig.close()
    assert e.firmware is not None
    time.sleep(0.05)
    assert not e.firmware.armed, "close() disarms the rig at once"


def test_canrig_corrupt_frames_counted_never_delivered() -> None:
    ch = fresh_channel()
    rig = default_device("can", "virtual", ch)
    tx = can.Bus(interface="virtual", channel=ch)
    rig.open()
    try:
        c = CanCodec(1)
        good = c.encode_sample(1, 0.5, 0.0, 0)
        bad = bytearray(c.encode_sample(2, 9.0, 0.0, 0))
        bad[1] ^= 0x10
        for data in (good, bytes(bad)):
            tx.send(can.Message(arbitration_id=c.sample_id, is_extended_id=False, data=data))
        tx.send(can.Message(arbitration_id=0x555, is_extended_id=False, data=b"\x00" * 8))
        time.sleep(0.01)
        s = Sample()
        rig.read(s)
        assert (s.status, s.seq, s.y_v) == (STATUS_OK, 1, pytest.approx(0.5))
        assert rig.counters()["rejected_bad_crc"] == 1
        rig.read(s)
        assert s.status == STATUS_STALE and s.y_v == pytest.approx(0.5)
    finally:
        rig.close()
        tx.shutdown()


def test_canrig_sequence_unwraps() -> None:
    ch = fresh_channel()
    rig = default_device("can", "virtual", ch)
    tx = can.Bus(interface="virtual", channel=ch)
    rig.open()
    try:
        c = CanCodec(1)
        s = Sample()
        seqs = []
        for raw in (65534, 65535, 0, 2):
            tx.send(can.Message(arbitration_id=c.sample_id, is_extended_id=False,
                                data=c.encode_sample(raw, 0.0, 0.0, 0)))
            time.sleep(0.002)
            rig.read(s)
            seqs.append(s.seq)
        assert seqs == [65534, 65535, 65536, 65538]
        assert rig.counters()["seq_lost"] == 1
    finally:
        rig.close()
        tx.shutdown()


def test_canrig_errors() -> None:
    rig = default_device("can", "virtual", fresh_channel())
    with pytest.raises(HalReadError):
        rig.read(Sample())
    with pytest.raises(HalWriteError):
        rig.write(0.0)
    rig.close()
    rig.open()
    with pytest.raises(HalWriteError, match="u_v"):
        rig.write(float("nan"))
    rig.close()
    rig.close()
    with pytest.raises(HalError):
        rig.read(Sample())
    with pytest.raises(HalDependencyError, match="no_such_interface"):
        default_device("can", "no_such_interface", "x").open()
    with pytest.raises(ValueError):
        default_device("can", "virtual", "x", node_id=200)


def test_canrig_refuses_a_rig_of_another_protocol_version() -> None:
    """A version 1 rig's RigStatus (CRC-valid, ProtocolVersion 1): the first read raises
    naming both versions instead of commanding the rig in a layout it rejects."""
    ch = fresh_channel()
    rig = default_device("can", "virtual", ch, listen_s=0.0)
    tx = can.Bus(interface="virtual", channel=ch)
    rig.open()
    try:
        c = CanCodec(1)
        body = bytearray(hcan.STATUS_FRAME.pack(1, 0, 0, 1, 0, 0, 1, 0))
        body[7] = c.crc(c.status_id, body)
        tx.send(can.Message(arbitration_id=c.status_id, is_extended_id=False, data=bytes(body)))
        time.sleep(0.01)
        with pytest.raises(HalReadError, match="protocol version 1, this host version 2"):
            rig.read(Sample())
    finally:
        rig.close()
        tx.shutdown()


def _socketcan_available() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (AttributeError, OSError):
        return False
    return True


def test_socketcan_missing_is_an_open_error() -> None:
    if _socketcan_available():
        pytest.skip("hardware: SocketCAN present; this checks the error path without it")
    with pytest.raises(HalOpenError, match="socketcan/can0"):
        default_device("can", "socketcan", "can0").open()


@pytest.mark.skipif(not _socketcan_available(), reason="hardware: SocketCAN (AF_CAN) not available here")
def test_socketcan_vcan0_round_trip() -> None:  # pragma: no cover - rig machines only
    e = EmulatorThread(transport="can", can_interface="socketcan", can_channel="vcan0").start()
    rig = default_device("can", "socketcan", "vcan0", read_timeout_s=0.02)
    try:
        rig.open()
        s = Sample()
        read_ok(rig, s)
        rig.write(1.0)
    finally:
        rig.close()
        e.stop()


def test_canrig_bus_failure_becomes_hal_errors() -> None:
    rig = default_device("can", "virtual", fresh_channel())
    rig.open()
    try:
        assert rig._bus is not None
        rig._bus.shutdown()  # the bus fails under the backend
        with pytest.raises(HalReadError, match="virtual/"):
            rig.read(Sample())
        with pytest.raises(HalWriteError, match="virtual/"):
            rig.write(0.0)
    finally:
        rig.close()


def test_second_daemon_on_the_same_can_node_is_refused(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The lock file per interface/channel/node: a second CanRig on this host fails at
    open, before it sends anything; another node on the same bus is not affected."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    ch = fresh_channel()
    spy = can.Bus(interface="virtual", channel=ch)
    a = default_device("can", "virtual", ch, listen_s=0.0)
    a.open()
    try:
        b = default_device("can", "virtual", ch, listen_s=0.0)
        with pytest.raises(HalOpenError, match="in use by another process"):
            b.open()
        other = default_device("can", "virtual", ch, node_id=2, listen_s=0.0)
        other.open()
        other.close()
        assert spy.recv(0.05) is not None  # the other node's closing disarm
        assert spy.recv(0.0) is None  # and nothing from the refused one
        assert (tmp_path / f"maglev-rt-can-virtual-{ch}-node1.lock").exists()
    finally:
        a.close()
        spy.shutdown()
    b.open()  # free again once the first closed
    b.close()


def test_another_hosts_commands_on_the_node_refuse_the_start() -> None:
    """Another host (a second bus object in a thread, as a daemon elsewhere on the bus)
    commands node 1 at 200 Hz: CanRig hears it within listen_s and refuses to open."""
    import threading

    ch = fresh_channel()
    other = can.Bus(interface="virtual", channel=ch)
    codec = CanCodec(1)
    stop = threading.Event()

    def command() -> None:
        seq = 0
        while not stop.wait(0.005):
            seq += 1
            other.send(can.Message(arbitration_id=codec.command_id, is_extended_id=False,
                                   data=codec.encode_command(seq, 0.0, 1)))

    t = threading.Thread(target=command, daemon=True)
    t.start()
    try:
        rig = default_device("can", "virtual", ch, listen_s=0.05)
        with pytest.raises(HalOpenError, match="another host is commanding node 1"):
            rig.open()
        assert rig._lock._fd is None  # the refused start let go of the node's lock
    finally:
        stop.set()
        t.join(1.0)
        other.shutdown()
    quiet = default_device("can", "virtual", ch, listen_s=0.05)  # once it stopped, the node is free
    quiet.open()
    quiet.close()
