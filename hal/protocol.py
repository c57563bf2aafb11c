"""Wire format shared by the serial and CAN backends and the rig emulator.

Pure functions and small classes, no I/O: the reference implementation of
``docs/serial-protocol.md``, the single home of the specification (messages and flags:
section 1; COBS framing, CRC-16 and the byte layouts: section 2; what a receiver rejects,
in which order: section 3; versions: section 5). The CAN mapping of the same messages is
:mod:`hal.can` (section 6); its CRC-8 lives here because the emulator shares it.
One piece (over 450 lines): one document's messages, kept beside their decoder.
"""

from __future__ import annotations

import binascii
import math
import struct
from collections.abc import Iterator
from typing import NamedTuple

#: Protocol version carried in every serial frame (and in the CAN STATUS frame).
#: Version 2: COMMAND names its SAMPLE (``sample_seq``), STATUS reports the pairing.
PROTOCOL_VERSION = 2

TYPE_SAMPLE = 0x01
TYPE_COMMAND = 0x02
TYPE_STATUS = 0x03
TYPE_CONFIG = 0x04

#: Volts per LSB of every voltage field (0.5 mV).
VOLT_LSB_V = 0.0005
#: Largest magnitude of a valid voltage field, in V, and in LSB.
VOLT_MAX_V = 10.0
VOLT_MAX_RAW = 20000

# Flags: docs/serial-protocol.md, section 1 (SAMPLE/STATUS rig state; COMMAND).
FLAG_ARMED = 0x01  #: the rig applies the host's commands
FLAG_WATCHDOG = 0x02  #: the rig's watchdog tripped (latched): coil at the safe value
FLAG_SENSOR_FAULT = 0x04  #: the sensor reading is unusable: the host marks it invalid
RIG_FLAGS_MASK = FLAG_ARMED | FLAG_WATCHDOG | FLAG_SENSOR_FAULT
FLAG_CMD_ARM = 0x01  #: apply ``u``; without it the rig drives its safe value (disarm)
FLAG_CMD_CLEAR_WATCHDOG = 0x02  #: clear a latched watchdog trip (else ignored)
CMD_FLAGS_MASK = FLAG_CMD_ARM | FLAG_CMD_CLEAR_WATCHDOG

#: Coil voltage the rig drives on a watchdog trip or when disarmed (V): no current.
SAFE_U_V = -3.0

#: Valid ``watchdog_ms`` of a CONFIG message (a value outside is a ``bad_field``).
WATCHDOG_MS_MIN = 1
WATCHDOG_MS_MAX = 60000

#: Rejection reasons counted by the decoders.
REJECT_REASONS = ("bad_cobs", "bad_crc", "bad_length", "unknown_type", "bad_version",
                  "bad_field")

_HEADER = struct.Struct("<BB")
_CRC = struct.Struct("<H")
SAMPLE_BODY = struct.Struct("<IIhhB")
COMMAND_BODY = struct.Struct("<IIhB")
STATUS_BODY = struct.Struct("<IIBBBHHIIIHHHHH")
CONFIG_BODY = struct.Struct("<IHB")

#: Exact payload length (header + body + CRC) of each message type.
PAYLOAD_LEN = {t: 2 + body.size + 2 for t, body in (
    (TYPE_SAMPLE, SAMPLE_BODY), (TYPE_COMMAND, COMMAND_BODY), (TYPE_STATUS, STATUS_BODY),
    (TYPE_CONFIG, CONFIG_BODY))}
MAX_PAYLOAD_LEN = max(PAYLOAD_LEN.values())


class SampleMsg(NamedTuple):
    """SAMPLE, rig -> host: one sensor reading.

    Attributes
    ----------
    seq : rig sequence number (u32 on serial, u16 rolling counter on CAN).
    t_us : rig clock in us when sampled (u32, wraps; 0 on CAN, which does not carry it).
    y_v : sensor voltage in V.
    u_applied_v : coil-driver voltage the rig applies at that instant, in V.
    flags : ``FLAG_ARMED | FLAG_WATCHDOG | FLAG_SENSOR_FAULT``.
    """

    seq: int
    t_us: int
    y_v: float
    u_applied_v: float
    flags: int


class CommandMsg(NamedTuple):
    """COMMAND, host -> rig.

    Attributes
    ----------
    seq : host sequence number (u32 on serial, u16 on CAN).
    u_v : coil-driver voltage to apply, in V.
    flags : ``FLAG_CMD_ARM | FLAG_CMD_CLEAR_WATCHDOG``.
    sample_seq : the rig sequence number of the SAMPLE this command was computed from
        (u32 on serial, its low 16 bits on CAN; 0: no sample yet).
    """

    seq: int
    u_v: float
    flags: int
    sample_seq: int = 0


class StatusMsg(NamedTuple):
    """STATUS / heartbeat, rig -> host: the fields of docs/serial-protocol.md, section 2.

    CAN's RigStatus carries ``seq`` (u8), ``fw_*``, ``flags``, ``watchdog_trips`` and
    ``frames_bad`` (mod 256) only; the others decode as 0 (section 6), the pairing
    report (``s2c_us``, ``sample_age_us`` in us; the ``answers_*`` counts, section 4a)
    comes in :class:`TimingMsg`. ``uptime_ms`` and ``watchdog_ms`` are in ms.
    """

    seq: int
    uptime_ms: int
    fw_major: int
    fw_minor: int
    flags: int
    watchdog_ms: int
    watchdog_trips: int
    commands_ok: int
    frames_bad: int
    last_cmd_seq: int
    s2c_us: int = 0
    sample_age_us: int = 0
    answers_duplicate: int = 0
    answers_stale: int = 0
    answers_reordered: int = 0


class TimingMsg(NamedTuple):
    """CAN's RigTiming (rig -> host): :class:`StatusMsg`'s pairing fields (counts mod 256)."""

    s2c_us: int
    sample_age_us: int
    answers_duplicate: int
    answers_stale: int
    answers_reordered: int


class ConfigMsg(NamedTuple):
    """CONFIG, host -> rig: ``seq`` (u32), ``watchdog_ms`` to enforce from now on (ms,
    :data:`WATCHDOG_MS_MIN` .. :data:`WATCHDOG_MS_MAX`), ``flags`` (reserved, 0)."""

    seq: int
    watchdog_ms: int
    flags: int


Message = SampleMsg | CommandMsg | StatusMsg | ConfigMsg | TimingMsg


# --------------------------------------------------------------------------- scaling


def volts_to_raw(v: float) -> int:
    """Fixed-point voltage (LSB 0.5 mV) for ``v`` volts; ValueError if NaN or outside
    +-:data:`VOLT_MAX_V`."""
    if not -VOLT_MAX_V <= v <= VOLT_MAX_V:  # also catches NaN
        raise ValueError(f"voltage {v!r} V outside the wire range +-{VOLT_MAX_V} V")
    return round(v / VOLT_LSB_V)


def clip_volts(v: float) -> float:
    """Clip ``v`` to the wire range (NaN becomes 0.0); for senders that must not fail."""
    if math.isnan(v):
        return 0.0
    return min(VOLT_MAX_V, max(-VOLT_MAX_V, v))


# --------------------------------------------------------------------------- CRCs


def _crc_table(poly: int, width: int) -> tuple[int, ...]:
    """Lookup table of a ``width``-bit CRC of polynomial ``poly``, MSB first."""
    top, table = 1 << (width - 1), []
    for byte in range(256):
        crc = byte << (width - 8)
        for _ in range(8):
            crc = ((crc << 1) ^ poly) if crc & top else (crc << 1)
        table.append(crc & ((1 << width) - 1))
    return tuple(table)


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data``, computed in C by :func:`binascii.crc_hqx`."""
    return binascii.crc_hqx(data, 0xFFFF)


#: CRC-8/SAE-J1850 lookup table (poly 0x1D, MSB first), as in AUTOSAR E2E profile 1.
CRC8_TABLE = _crc_table(0x1D, 8)


def crc8(data: bytes | bytearray | memoryview, crc: int = 0xFF) -> int:
    """CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF): ``crc8(b"123456789") == 0x4B``."""
    table = CRC8_TABLE
    for b in data:
        crc = table[crc ^ b]
    return crc ^ 0xFF


# --------------------------------------------------------------------------- COBS


def cobs_encode(data: bytes | bytearray) -> bytes:
    """COBS-encode ``data`` (no delimiter appended). The result contains no 0x00."""
    out = bytearray()
    for seg in bytes(data).split(b"\x00"):
        while len(seg) >= 254:
            out.append(0xFF)
            out += seg[:254]
            seg = seg[254:]
        out.append(len(seg) + 1)
        out += seg
    return bytes(out)


def cobs_decode_into(src: bytearray | bytes, n: int, dst: bytearray) -> int:
    """COBS-decode ``src[:n]`` into ``dst``; return the decoded length, or -1 if invalid.

    Invalid: a 0x00 inside the frame, a block running past the end, or output longer
    than ``dst``. Never raises.
    """
    i = o = 0
    cap = len(dst)
    while i < n:
        code = src[i]
        if code == 0:
            return -1
        end = i + code
        if end > n:
            return -1
        length = code - 1
        if o + length > cap:
            return -1
        if length:
            blk = src[i + 1 : end]
            if 0 in blk:
                return -1
            dst[o : o + length] = blk
            o += length
        i = end
        if code != 0xFF and i < n:
            if o >= cap:
                return -1
            dst[o] = 0
            o += 1
    return o


# --------------------------------------------------------------------------- encoding


def _frame(msg_type: int, body: bytes) -> bytes:
    payload = _HEADER.pack(PROTOCOL_VERSION, msg_type) + body
    return cobs_encode(payload + _CRC.pack(crc16(payload))) + b"\x00"


def encode_sample(seq: int, t_us: int, y_v: float, u_applied_v: float, flags: int) -> bytes:
    """One SAMPLE frame, COBS-encoded, with its 0x00 delimiter.

    ``seq`` and ``t_us`` are taken modulo 2**32; voltages must be within +-10 V
    (:func:`volts_to_raw` raises ``ValueError`` otherwise).
    """
    body = SAMPLE_BODY.pack(
        seq & 0xFFFFFFFF, t_us & 0xFFFFFFFF, volts_to_raw(y_v), volts_to_raw(u_applied_v),
        flags & 0xFF,
    )
    return _frame(TYPE_SAMPLE, body)


def encode_command(seq: int, u_v: float, flags: int, sample_seq: int = 0) -> bytes:
    """One COMMAND frame with its delimiter (``seq`` and ``sample_seq``, the SAMPLE it
    answers, modulo 2**32)."""
    body = COMMAND_BODY.pack(seq & 0xFFFFFFFF, sample_seq & 0xFFFFFFFF, volts_to_raw(u_v),
                             flags & 0xFF)
    return _frame(TYPE_COMMAND, body)


def encode_status(msg: StatusMsg) -> bytes:
    """One STATUS frame with its delimiter; counters are taken modulo their width."""
    body = STATUS_BODY.pack(
        msg.seq & 0xFFFFFFFF, msg.uptime_ms & 0xFFFFFFFF, msg.fw_major & 0xFF,
        msg.fw_minor & 0xFF, msg.flags & 0xFF, min(msg.watchdog_ms, 0xFFFF),
        msg.watchdog_trips & 0xFFFF, msg.commands_ok & 0xFFFFFFFF,
        msg.frames_bad & 0xFFFFFFFF, msg.last_cmd_seq & 0xFFFFFFFF,
        min(msg.s2c_us, 0xFFFF), min(msg.sample_age_us, 0xFFFF),
        msg.answers_duplicate & 0xFFFF, msg.answers_stale & 0xFFFF,
        msg.answers_reordered & 0xFFFF,
    )
    return _frame(TYPE_STATUS, body)


def checked_watchdog_ms(watchdog_ms: int) -> int:
    """``watchdog_ms``, checked against CONFIG's range (ValueError outside
    :data:`WATCHDOG_MS_MIN` .. :data:`WATCHDOG_MS_MAX`)."""
    if not WATCHDOG_MS_MIN <= watchdog_ms <= WATCHDOG_MS_MAX:
        raise ValueError(f"watchdog_ms={watchdog_ms} outside {WATCHDOG_MS_MIN}.."
                         f"{WATCHDOG_MS_MAX}")
    return watchdog_ms


def encode_config(seq: int, watchdog_ms: int) -> bytes:
    """One CONFIG frame with its delimiter (``seq`` modulo 2**32; ValueError as
    :func:`checked_watchdog_ms`)."""
    body = CONFIG_BODY.pack(seq & 0xFFFFFFFF, checked_watchdog_ms(watchdog_ms), 0)
    return _frame(TYPE_CONFIG, body)


# --------------------------------------------------------------------------- decoding


class Rejections:
    """What the serial and CAN decoders count: ``frames_ok`` and ``rejected`` by reason."""

    __slots__ = ()
    frames_ok: int
    rejected: dict[str, int]

    @property
    def frames_bad(self) -> int:
        """Total rejected frames."""
        return sum(self.rejected.values())

    def counters(self) -> dict[str, int]:
        """``frames_ok`` and one ``rejected_<reason>`` entry per reason."""
        return {"frames_ok": self.frames_ok,
                **{f"rejected_{k}": v for k, v in self.rejected.items()}}


class StreamDecoder(Rejections):
    """Streaming serial decoder: feed bytes in any chunking, get valid messages.

    Never raises on any input; counts every rejected frame once in :attr:`rejected`, by
    its first failing check in the order of docs/serial-protocol.md, section 3 (empty
    frames are not counted). A CRC-valid frame of another version sets
    :attr:`other_version`. Reuses preallocated frame and payload buffers: a valid frame
    allocates only its message tuple.

    Parameters
    ----------
    max_frame_len : longest encoded frame accepted (bytes, without delimiter); longer
        runs are counted as ``bad_length`` and skipped up to the next delimiter.
    """

    __slots__ = (
        "_frame", "_n", "_overflow", "_payload", "_skip_first", "frames_ok", "other_version",
        "rejected",
    )

    def __init__(self, max_frame_len: int = 64) -> None:
        self._frame = bytearray(max_frame_len)
        self._n = 0
        self._overflow = False
        self._payload = bytearray(max_frame_len)
        self._skip_first = False
        #: Valid frames decoded.
        self.frames_ok = 0
        #: The version of the newest CRC-valid frame of another protocol version (None).
        self.other_version: int | None = None
        #: Rejected frames by reason (keys: :data:`REJECT_REASONS`).
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)

    def resync(self) -> None:
        """Drop the partial frame; the next frame is decoded but not counted if bad.

        For (re)connecting to a stream that may be mid-frame, e.g. right after opening a
        port: the first fragment is not an error of the link.
        """
        self._n = 0
        self._overflow = False
        self._skip_first = True

    def feed(self, data: bytes | bytearray) -> Iterator[Message]:
        """Consume ``data`` and yield every valid message completed by it, in order."""
        start = 0
        end = len(data)
        frame = self._frame
        cap = len(frame)
        while start < end:
            idx = data.find(0, start)
            stop = end if idx < 0 else idx
            length = stop - start
            if length:
                n = self._n
                if self._overflow or n + length > cap:
                    self._overflow = True
                else:
                    frame[n : n + length] = data[start:stop]
                    self._n = n + length
            if idx < 0:
                return
            start = idx + 1
            quiet = self._skip_first
            self._skip_first = False
            if self._overflow:
                self._overflow = False
                self._n = 0
                if not quiet:
                    self.rejected["bad_length"] += 1
                continue
            n = self._n
            if n == 0:
                continue
            self._n = 0
            msg = self._check_frame(n)
            if isinstance(msg, str):
                if not quiet:
                    self.rejected[msg] += 1
            else:
                self.frames_ok += 1
                yield msg

    def _check_frame(self, n: int) -> Message | str:
        """The message in the buffer, or the name of the first check it fails."""
        p = self._payload
        length = cobs_decode_into(self._frame, n, p)
        if length < 0:
            return "bad_cobs"
        if length < 4 or length > MAX_PAYLOAD_LEN:
            return "bad_length"
        (crc_rx,) = _CRC.unpack_from(p, length - 2)
        if binascii.crc_hqx(memoryview(p)[: length - 2], 0xFFFF) != crc_rx:
            return "bad_crc"
        version, msg_type = _HEADER.unpack_from(p, 0)
        if version != PROTOCOL_VERSION:
            self.other_version = version
            return "bad_version"
        expected = PAYLOAD_LEN.get(msg_type)
        if expected is None:
            return "unknown_type"
        if length != expected:
            return "bad_length"
        if msg_type == TYPE_SAMPLE:
            seq, t_us, y_raw, u_raw, flags = SAMPLE_BODY.unpack_from(p, 2)
            if (
                -VOLT_MAX_RAW <= y_raw <= VOLT_MAX_RAW
                and -VOLT_MAX_RAW <= u_raw <= VOLT_MAX_RAW
                and not flags & ~RIG_FLAGS_MASK
            ):
                return SampleMsg(seq, t_us, y_raw * VOLT_LSB_V, u_raw * VOLT_LSB_V, flags)
        elif msg_type == TYPE_COMMAND:
            seq, sample_seq, u_raw, flags = COMMAND_BODY.unpack_from(p, 2)
            if -VOLT_MAX_RAW <= u_raw <= VOLT_MAX_RAW and not flags & ~CMD_FLAGS_MASK:
                return CommandMsg(seq, u_raw * VOLT_LSB_V, flags, sample_seq)
        elif msg_type == TYPE_STATUS:
            fields = STATUS_BODY.unpack_from(p, 2)
            if not fields[4] & ~RIG_FLAGS_MASK:
                return StatusMsg._make(fields)
        else:
            seq, watchdog_ms, flags = CONFIG_BODY.unpack_from(p, 2)
            if WATCHDOG_MS_MIN <= watchdog_ms <= WATCHDOG_MS_MAX and not flags:
                return ConfigMsg(seq, watchdog_ms, flags)
        return "bad_field"


class SeqUnwrapper:
    """Unwrap a ``bits``-wide rolling sequence number into a monotonic int.

    A forward step of ``d`` (modulo ``2**bits``, ``0 < d < 2**(bits-1)``) adds ``d`` and
    counts ``d - 1`` lost frames; a repeat (``d == 0``) is reported as a duplicate;
    anything else (a step backwards: reordering or a rig reboot) resynchronises on the
    new value, still increasing, and is counted in :attr:`resyncs`.
    """

    __slots__ = ("_half", "_last_raw", "_mask", "lost", "resyncs", "value")

    def __init__(self, bits: int) -> None:
        self._mask = (1 << bits) - 1
        self._half = 1 << (bits - 1)
        self._last_raw = -1
        #: The unwrapped sequence number of the last accepted frame (-1 before any).
        self.value = -1
        #: Frames missing from the sequence.
        self.lost = 0
        #: Backward steps (resynchronisations).
        self.resyncs = 0

    def reset(self) -> None:
        """Forget the history (after reopening a device)."""
        self._last_raw = -1
        self.value = -1

    def update(self, raw: int) -> bool:
        """Take the next raw sequence number; False if it repeats the previous one."""
        if self._last_raw < 0:
            self._last_raw = raw
            self.value = raw
            return True
        d = (raw - self._last_raw) & self._mask
        if d == 0:
            return False
        self._last_raw = raw
        if d < self._half:
            self.lost += d - 1
            self.value += d
        else:
            self.resyncs += 1
            self.value += 1
        return True
