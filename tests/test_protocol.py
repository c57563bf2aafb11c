"""hal.protocol: CRCs, COBS, message round trips, the streaming decoder under bad input."""

from __future__ import annotations

import random
import struct
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hal import protocol as P  # noqa: N812
from hal.protocol import CommandMsg, SampleMsg, StatusMsg, StreamDecoder

# ----------------------------------------------------------------------------- CRCs


def encode(msg: P.Message) -> bytes:
    """Any serial message tuple as its frame (the encoder of its type)."""
    if isinstance(msg, SampleMsg):
        return P.encode_sample(msg.seq, msg.t_us, msg.y_v, msg.u_applied_v, msg.flags)
    if isinstance(msg, CommandMsg):
        return P.encode_command(msg.seq, msg.u_v, msg.flags, msg.sample_seq)
    assert isinstance(msg, StatusMsg)
    return P.encode_status(msg)


def test_crc16_check_value() -> None:
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(b"") == 0xFFFF


@given(st.binary(max_size=300))
def test_crc16_is_the_table_driven_crc_of_the_document(data: bytes) -> None:
    """docs/serial-protocol.md, section 2: the table-driven form a firmware may port."""
    table = []
    for i in range(256):
        c = i << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    crc = 0xFFFF
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    assert crc == P.crc16(data)


def test_crc8_check_value() -> None:
    assert P.crc8(b"123456789") == 0x4B


# ----------------------------------------------------------------------------- COBS

def _decode(data: bytes) -> bytes | None:
    """COBS-decode with the decoder's own in-place routine (``None``: not valid COBS)."""
    dst = bytearray(len(data) + 1)
    n = P.cobs_decode_into(data, len(data), dst)
    return None if n < 0 else bytes(dst[:n])


COBS_VECTORS = [
    (b"", b"\x01"),
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
]


@pytest.mark.parametrize(("raw", "enc"), COBS_VECTORS)
def test_cobs_vectors(raw: bytes, enc: bytes) -> None:
    assert P.cobs_encode(raw) == enc
    assert _decode(enc) == raw


@pytest.mark.parametrize("n", [253, 254, 255, 508, 509, 600])
def test_cobs_long_runs_without_zero(n: int) -> None:
    raw = bytes((i % 255) + 1 for i in range(n))
    enc = P.cobs_encode(raw)
    assert 0 not in enc
    assert enc[0] == (0xFF if n >= 254 else n + 1)
    assert _decode(enc) == raw


@given(st.binary(max_size=700))
def test_cobs_round_trip(raw: bytes) -> None:
    enc = P.cobs_encode(raw)
    assert 0 not in enc
    assert len(enc) <= len(raw) + 1 + len(raw) // 254 + 1
    assert _decode(enc) == raw


@pytest.mark.parametrize("bad", [b"\x05\x11\x22", b"\x02\x00", b"\x00", b"\x03\x11"])
def test_cobs_invalid(bad: bytes) -> None:
    assert _decode(bad) is None


def test_cobs_decode_into_respects_capacity() -> None:
    enc = P.cobs_encode(b"\x01" * 40)
    assert P.cobs_decode_into(enc, len(enc), bytearray(10)) == -1


# ----------------------------------------------------------------------------- messages


def decode_all(data: bytes) -> list[P.Message]:
    return list(StreamDecoder().feed(data))


def test_sample_round_trip_and_size() -> None:
    f = P.encode_sample(123456, 987654321, -1.2345, 4.9995, P.FLAG_ARMED)
    assert f.endswith(b"\x00") and 0 not in f[:-1]
    assert len(f) == P.PAYLOAD_LEN[P.TYPE_SAMPLE] + 2
    assert decode_all(f) == [SampleMsg(123456, 987654321, -1.2345, 4.9995, P.FLAG_ARMED)]


def test_command_round_trip_names_its_sample() -> None:
    f = P.encode_command(2**32 + 5, -3.0, P.FLAG_CMD_ARM | P.FLAG_CMD_CLEAR_WATCHDOG,
                         2**32 + 77)
    assert decode_all(f) == [CommandMsg(5, -3.0, 3, 77)]
    assert decode_all(encode(CommandMsg(6, 1.0, 1, 9))) == [CommandMsg(6, 1.0, 1, 9)]


def test_status_round_trip_with_the_pairing_report() -> None:
    s = StatusMsg(7, 12345, 1, 2, P.FLAG_WATCHDOG, 100, 3, 4000, 17, 3999, 150, 180, 4, 5, 6)
    assert decode_all(P.encode_status(s)) == [s]
    assert decode_all(encode(s)) == [s]
    big = s._replace(s2c_us=70000, sample_age_us=99999, answers_duplicate=65537)
    (m,) = decode_all(encode(big))
    assert isinstance(m, StatusMsg)
    assert (m.s2c_us, m.sample_age_us, m.answers_duplicate) == (65535, 65535, 1)


def test_another_version_is_rejected_and_named() -> None:
    """A version 1 COMMAND (the layout without sample_seq) passes its CRC but not the
    version check; the decoder names the version for the host's message."""
    dec = StreamDecoder()
    v1 = raw_frame(bytes([1, P.TYPE_COMMAND]) + struct.pack("<IhB", 1, 2000, 3))
    assert list(dec.feed(v1)) == [] and dec.rejected["bad_version"] == 1
    assert dec.other_version == 1 and P.PROTOCOL_VERSION == 2


@pytest.mark.parametrize("v", [-10.0, 10.0, 0.0, -0.0005, 9.9995])
def test_voltage_range_edges_encode(v: float) -> None:
    (m,) = decode_all(P.encode_sample(1, 0, v, v, 0))
    assert isinstance(m, SampleMsg)
    assert m.y_v == pytest.approx(v, abs=1e-12)


@pytest.mark.parametrize("v", [10.0006, -10.001, float("nan"), float("inf")])
def test_voltage_outside_range_refused_by_encoder(v: float) -> None:
    with pytest.raises(ValueError):
        P.encode_command(1, v, P.FLAG_CMD_ARM)


def test_clip_volts() -> None:
    assert P.clip_volts(12.0) == 10.0
    assert P.clip_volts(-12.0) == -10.0
    assert P.clip_volts(float("nan")) == 0.0


@given(
    seq=st.integers(0, 2**32 - 1), t_us=st.integers(0, 2**32 - 1),
    y=st.integers(-P.VOLT_MAX_RAW, P.VOLT_MAX_RAW), u=st.integers(-P.VOLT_MAX_RAW, P.VOLT_MAX_RAW),
    flags=st.integers(0, P.RIG_FLAGS_MASK),
)
def test_sample_round_trip_property(seq: int, t_us: int, y: int, u: int, flags: int) -> None:
    y_v, u_v = y * P.VOLT_LSB_V, u * P.VOLT_LSB_V
    (m,) = decode_all(P.encode_sample(seq, t_us, y_v, u_v, flags))
    assert m == SampleMsg(seq, t_us, y * P.VOLT_LSB_V, u * P.VOLT_LSB_V, flags)


# ----------------------------------------------------------------------------- decoder


def raw_frame(payload_wo_crc: bytes, crc: int | None = None) -> bytes:
    c = P.crc16(payload_wo_crc) if crc is None else crc
    return P.cobs_encode(payload_wo_crc + c.to_bytes(2, "little")) + b"\x00"


def sample_payload(version: int = 2, msg_type: int = P.TYPE_SAMPLE, y_raw: int = 0,
                   flags: int = 0, extra: bytes = b"") -> bytes:
    return bytes([version, msg_type]) + P.SAMPLE_BODY.pack(1, 2, y_raw, 0, flags) + extra


@pytest.mark.parametrize(
    ("frame", "reason"),
    [
        (b"\x05\x11\x22\x00", "bad_cobs"),
        (raw_frame(b"\x01"), "bad_length"),
        (raw_frame(sample_payload(extra=b"\x00")), "bad_length"),
        (raw_frame(sample_payload(), crc=0x1234), "bad_crc"),
        (raw_frame(sample_payload(version=1)), "bad_version"),
        (raw_frame(sample_payload(msg_type=0x7F)), "unknown_type"),
        (raw_frame(sample_payload(y_raw=20001)), "bad_field"),
        (raw_frame(sample_payload(y_raw=-20001)), "bad_field"),
        (raw_frame(sample_payload(flags=0x08)), "bad_field"),
        (raw_frame(bytes([2, P.TYPE_COMMAND]) + P.COMMAND_BODY.pack(1, 0, 0, 0x04)),
         "bad_field"),
        (raw_frame(bytes([2, P.TYPE_STATUS]) + P.STATUS_BODY.pack(*([0] * 4), 0x80,
                                                                *([0] * 10))), "bad_field"),
        (b"\x41" * 100 + b"\x00", "bad_length"),
    ],
)
def test_each_rejection_reason_is_counted(frame: bytes, reason: str) -> None:
    dec = StreamDecoder()
    good = P.encode_command(9, 1.0, 1)
    out = list(dec.feed(good + frame + good))
    assert out == [CommandMsg(9, 1.0, 1)] * 2, "the decoder resynchronises after a bad frame"
    assert dec.rejected[reason] == 1
    assert dec.frames_bad == 1
    assert dec.frames_ok == 2


def test_empty_frames_are_ignored_not_counted() -> None:
    dec = StreamDecoder()
    assert list(dec.feed(b"\x00\x00\x00")) == []
    assert dec.frames_bad == 0 and dec.frames_ok == 0


def test_resync_first_fragment_is_not_counted() -> None:
    f = P.encode_command(1, 0.5, 1)
    dec = StreamDecoder()
    dec.feed(b"\x05\x05")  # a partial frame pending
    dec.resync()
    assert list(dec.feed(f[5:] + f)) == [CommandMsg(1, 0.5, 1)]
    assert dec.frames_bad == 0
    assert list(dec.feed(f[5:])) == [] and dec.frames_bad == 1, "only the first is forgiven"


def test_resync_at_a_frame_boundary_keeps_the_first_frame() -> None:
    f = P.encode_command(1, 0.5, 1)
    dec = StreamDecoder()
    dec.resync()
    assert list(dec.feed(f)) == [CommandMsg(1, 0.5, 1)]


def test_byte_by_byte_feed() -> None:
    frames = [P.encode_sample(i, i, 0.001 * i, -0.001 * i, 0) for i in range(20)]
    dec = StreamDecoder()
    out = []
    for b in b"".join(frames):
        out.extend(dec.feed(bytes([b])))
    assert [m.seq for m in out] == list(range(20))


def test_counters_keys() -> None:
    c = StreamDecoder().counters()
    assert c["frames_ok"] == 0
    assert {f"rejected_{r}" for r in P.REJECT_REASONS} <= set(c)


def valid_stream(seed: int, n: int) -> tuple[list[P.Message], bytes]:
    rng = random.Random(seed)
    msgs: list[P.Message] = []
    for i in range(n):
        k = rng.randrange(3)
        if k == 0:
            msgs.append(SampleMsg(i, rng.getrandbits(32), rng.randint(-20000, 20000) * P.VOLT_LSB_V,
                                  rng.randint(-20000, 20000) * P.VOLT_LSB_V, rng.randint(0, 7)))
        elif k == 1:
            msgs.append(CommandMsg(i, rng.randint(-20000, 20000) * P.VOLT_LSB_V, rng.randint(0, 3),
                                   rng.getrandbits(32)))
        else:
            msgs.append(StatusMsg(i, rng.getrandbits(32), 1, 0, rng.randint(0, 7), 100, 2,
                                  rng.getrandbits(32), rng.getrandbits(32), rng.getrandbits(32),
                                  *(rng.getrandbits(16) for _ in range(5))))
    return msgs, b"".join(encode(m) for m in msgs)


def assert_valid(m: P.Message) -> None:
    """A yielded message never has an out-of-range field."""
    if isinstance(m, SampleMsg):
        assert -P.VOLT_MAX_V <= m.y_v <= P.VOLT_MAX_V
        assert -P.VOLT_MAX_V <= m.u_applied_v <= P.VOLT_MAX_V
        assert not m.flags & ~P.RIG_FLAGS_MASK
        assert 0 <= m.seq < 2**32
    elif isinstance(m, CommandMsg):
        assert -P.VOLT_MAX_V <= m.u_v <= P.VOLT_MAX_V
        assert not m.flags & ~P.CMD_FLAGS_MASK
    else:
        assert not m.flags & ~P.RIG_FLAGS_MASK


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    pos = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in pos:
        out.append(data[prev:p])
        prev = p
    out.append(data[prev:])
    return out


@settings(max_examples=300)
@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=8))
def test_random_bytes_never_raise_and_every_frame_is_accounted(
    data: bytes, cuts: list[int]
) -> None:
    dec = StreamDecoder()
    out = []
    for chunk in chunked(data, cuts):
        out.extend(dec.feed(chunk))
    for m in out:
        assert_valid(m)
    # Every non-empty segment terminated by a delimiter is either a message or one rejection.
    complete = [s for s in data.split(b"\x00")[:-1] if s]
    assert dec.frames_ok + dec.frames_bad == len(complete)
    assert dec.frames_ok == len(out)


@settings(max_examples=300)
@given(
    seed=st.integers(0, 2**31), n=st.integers(1, 12),
    mutations=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=6),
    cuts=st.lists(st.integers(0, 600), max_size=6),
)
def test_mutated_valid_streams(
    seed: int, n: int, mutations: list[tuple[int, int]], cuts: list[int]
) -> None:
    msgs, stream = valid_stream(seed, n)
    buf = bytearray(stream)
    for pos, xor in mutations:
        buf[pos % len(buf)] ^= xor
    data = bytes(buf)
    dec = StreamDecoder()
    out = []
    for chunk in chunked(data, cuts):
        out.extend(dec.feed(chunk))
    for m in out:
        assert_valid(m)
        assert m in msgs, "a corrupted frame must never decode to a message that was not sent"
    complete = [s for s in data.split(b"\x00")[:-1] if s]
    assert dec.frames_ok + dec.frames_bad == len(complete)
    if not mutations:
        assert out == msgs


@given(seed=st.integers(0, 2**31), pos=st.integers(0, 10_000), xor=st.integers(1, 255))
def test_single_byte_error_in_a_frame_is_always_rejected(seed: int, pos: int, xor: int) -> None:
    _msgs, stream = valid_stream(seed, 1)
    buf = bytearray(stream[:-1])  # keep the delimiter intact
    buf[pos % len(buf)] ^= xor
    dec = StreamDecoder()
    out = list(dec.feed(bytes(buf) + b"\x00"))
    assert out == []
    assert dec.frames_bad >= 1


# ----------------------------------------------------------------------------- sequence


def test_seq_unwrapper() -> None:
    u = P.SeqUnwrapper(16)
    assert u.update(65534) and u.value == 65534
    assert u.update(65535) and u.update(0) and u.value == 65536
    assert not u.update(0)
    assert u.update(3) and u.value == 65539 and u.lost == 2
    assert u.update(1) and u.resyncs == 1 and u.value == 65540
    u.reset()
    assert u.update(10) and u.value == 10


def test_spec_examples_in_docs() -> None:
    """The example frames printed in docs/serial-protocol.md."""
    from hal.can import CanCodec

    doc = (Path(__file__).resolve().parents[1] / "docs" / "serial-protocol.md").read_text()
    frames = {
        "sample": P.encode_sample(42, 123456, -0.25, 2.5, P.FLAG_ARMED),
        "command": P.encode_command(1, 1.0, 3, 42),
        "config": P.encode_config(1, 50),
        "status": P.encode_status(P.StatusMsg(7, 123456, 2, 0, P.FLAG_ARMED, 50, 0, 1200, 3,
                                              1199, 180, 230, 2, 1, 0)),
    }
    assert frames["sample"].hex(" ") == (
        "04 02 01 2a 01 01 04 40 e2 01 08 0c fe 88 13 01 6e ae 00")
    assert frames["command"].hex(" ") == (
        "04 02 02 01 01 01 02 2a 01 01 06 d0 07 03 b1 2d 00")
    assert frames["config"].hex(" ") == "04 02 04 01 01 01 02 32 01 03 dc c2 00"
    assert frames["status"].hex(" ") == (
        "04 02 03 07 01 01 04 40 e2 01 02 02 03 01 32 01 01 03 b0 04 01 02 03 01 01 03 af "
        "04 01 02 b4 02 e6 02 02 02 01 01 01 03 2b 7a 00")
    flat = " ".join(doc.split())
    for name, f in frames.items():  # the document wraps the longer frames: compare flat
        assert f.hex(" ") in flat, f"{name} frame not in docs/serial-protocol.md"
    c = CanCodec(1)
    can_frames = {
        "0x681 [8] d0 07 03 2a 00 01 00 3c": c.encode_command(1, 1.0, 3, 42),
        "0x680 [8] 0c fe 88 13 01 2a 00 54": c.encode_sample(42, -0.25, 2.5, 1),
        "0x685 [8] b4 00 e6 00 02 01 00 f2": c.encode_timing(P.TimingMsg(180, 230, 2, 1, 0)),
    }
    for text, data in can_frames.items():
        assert text.endswith(data.hex(" ")) and text in doc
    assert P.PAYLOAD_LEN == {P.TYPE_SAMPLE: 17, P.TYPE_COMMAND: 15, P.TYPE_STATUS: 41,
                             P.TYPE_CONFIG: 11}


def test_config_message_round_trip_and_field_checks() -> None:
    dec = P.StreamDecoder()
    assert list(dec.feed(P.encode_config(9, 50))) == [P.ConfigMsg(9, 50, 0)]
    with pytest.raises(ValueError):
        P.encode_config(1, 0)
    body = P.CONFIG_BODY.pack(1, 0, 0)  # watchdog 0 ms: out of range
    payload = bytes([2, P.TYPE_CONFIG]) + body
    frame = P.cobs_encode(payload + P.crc16(payload).to_bytes(2, "little")) + b"\0"
    assert list(dec.feed(frame)) == [] and dec.rejected["bad_field"] == 1
