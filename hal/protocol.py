"""Wire format shared by the serial and CAN backends and the rig emulator.

Pure functions and small classes, no I/O. The full specification, byte by byte, is
``docs/serial-protocol.md``; this module is its reference implementation.

Serial framing
--------------
::

    payload = version:u8 | type:u8 | body | crc16:u16le
    frame   = COBS(payload) | 0x00

* COBS (consistent overhead byte stuffing) removes every 0x00 from the payload so a
  single 0x00 delimits frames; a receiver resynchronises at the next 0x00 whatever it
  received before. Empty frames (``0x00 0x00``) are ignored, so a sender may send a
  0x00 first to flush a partial frame on the line.
* CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, not reflected, xorout 0; check value
  ``crc16(b"123456789") == 0x29B1``) over ``version | type | body``, stored little-endian.
  The hot path uses :func:`binascii.crc_hqx`, the same CRC in C; :func:`crc16_table` is
  the table-driven reference a firmware would port (the tests check they agree).
* Every multi-byte field is little-endian.

Messages (``version`` = :data:`PROTOCOL_VERSION`)
-------------------------------------------------
==========  ====  ==========  =====================================================
message     type  direction   body
==========  ====  ==========  =====================================================
SAMPLE      0x01  rig->host   seq u32, t_us u32, y i16, u_applied i16, flags u8
COMMAND     0x02  host->rig   seq u32, sample_seq u32, u i16, flags u8
STATUS      0x03  rig->host   seq u32, uptime_ms u32, fw_major u8, fw_minor u8,
                              flags u8, watchdog_ms u16, watchdog_trips u16,
                              commands_ok u32, frames_bad u32, last_cmd_seq u32,
                              s2c_us u16, sample_age_us u16, answers_duplicate u16,
                              answers_stale u16, answers_reordered u16
CONFIG      0x04  host->rig   seq u32, watchdog_ms u16, flags u8 (reserved, 0)
==========  ====  ==========  =====================================================

CONFIG sets the rig's watchdog time; the rig acknowledges by reporting it in STATUS
``watchdog_ms``. COMMAND ``sample_seq`` names the SAMPLE the command was computed from
(0: none yet); the rig pairs the two and reports in STATUS the exact sample-to-command
latency and sample age of the last paired command and how many commands answered a
sample twice (duplicate), late (stale: a newer sample had been sent) or out of order
(reordered). Version 2 added it; a frame of another version is ``bad_version``, and
:attr:`StreamDecoder.other_version` names it so that the host can say so.

Voltages are signed 16-bit fixed point, 1 LSB = :data:`VOLT_LSB_V` = 0.5 mV, valid
range +-10 V (raw +-20000; anything outside is rejected as an out-of-range field). The
range is the rig's analog range; the coil driver itself is limited to [-3, 5] V by the
rig. Reserved flag bits must be 0.

Decoding
--------
:class:`StreamDecoder` is fed bytes in any chunking and yields valid messages; it never
raises on any input and counts every rejection by reason (:data:`REJECT_REASONS`). It
reuses one preallocated frame buffer and one payload buffer, and precompiled
:class:`struct.Struct` objects; the only allocations per valid frame are the message
tuple itself.

The CAN mapping of the same messages (IDs, 8-byte layouts, rolling counter, CRC-8) is
in :mod:`hal.can` and ``docs/maglev.dbc``; the CRC-8 lives here because the emulator
shares it.

One piece (over 450 lines): it is the reference implementation of one document
(``docs/serial-protocol.md``), message by message, kept beside its decoder.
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

# SAMPLE / STATUS flags (rig state).
#: The rig is applying the host's commands (armed by a COMMAND with FLAG_CMD_ARM).
FLAG_ARMED = 0x01
#: The rig-side watchdog tripped: the coil is held at the safe value until re-armed.
FLAG_WATCHDOG = 0x02
#: The sensor reading is unusable (ADC error); the host marks the sample invalid.
FLAG_SENSOR_FAULT = 0x04
RIG_FLAGS_MASK = FLAG_ARMED | FLAG_WATCHDOG | FLAG_SENSOR_FAULT

# COMMAND flags.
#: Apply ``u``; without it the rig drives the coil to its safe value (disarm).
FLAG_CMD_ARM = 0x01
#: Clear a latched watchdog trip (re-arm after a trip); ignored if none is latched.
FLAG_CMD_CLEAR_WATCHDOG = 0x02
CMD_FLAGS_MASK = FLAG_CMD_ARM | FLAG_CMD_CLEAR_WATCHDOG

#: Coil voltage the rig drives on a watchdog trip or when disarmed (V): no current.
SAFE_U_V = -3.0

#: Valid ``watchdog_ms`` of a CONFIG message (a value outside is a ``bad_field``).
WATCHDOG_MS_MIN = 1
WATCHDOG_MS_MAX = 60000

#: Rejection reasons counted by the decoders.
REJECT_REASONS = (
    "bad_cobs",
    "bad_crc",
    "bad_length",
    "unknown_type",
    "bad_version",
    "bad_field",
)

_HEADER = struct.Struct("<BB")
_CRC = struct.Struct("<H")
SAMPLE_BODY = struct.Struct("<IIhhB")
COMMAND_BODY = struct.Struct("<IIhB")
STATUS_BODY = struct.Struct("<IIBBBHHIIIHHHHH")
CONFIG_BODY = struct.Struct("<IHB")

#: Exact payload length (header + body + CRC) of each message type.
PAYLOAD_LEN = {
    TYPE_SAMPLE: 2 + SAMPLE_BODY.size + 2,
    TYPE_COMMAND: 2 + COMMAND_BODY.size + 2,
    TYPE_STATUS: 2 + STATUS_BODY.size + 2,
    TYPE_CONFIG: 2 + CONFIG_BODY.size + 2,
}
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
    """STATUS / heartbeat, rig -> host (CAN carries a subset; absent fields are 0).

    Attributes
    ----------
    seq : status counter (u32 on serial, u8 on CAN).
    uptime_ms : rig uptime in ms (u32; 0 on CAN).
    fw_major, fw_minor : firmware version.
    flags : rig state flags as in SAMPLE.
    watchdog_ms : the rig's watchdog timeout in ms (0 on CAN).
    watchdog_trips : number of watchdog trips since boot (u16; u8 on CAN).
    commands_ok : valid COMMAND frames received (u32; 0 on CAN).
    frames_bad : rejected incoming frames (u32; u8 on CAN).
    last_cmd_seq : sequence number of the last valid COMMAND (0 on CAN).
    s2c_us : sample-to-command latency of the last paired COMMAND: its SAMPLE sent to the
        COMMAND received, us on the rig's clock (saturates at 65535; 0 before any). On CAN
        in :class:`TimingMsg`, as are the next four.
    sample_age_us : that COMMAND's sample age: the SAMPLE's sampling instant to the
        COMMAND received, us (saturates at 65535).
    answers_duplicate : COMMANDs naming the sample the previous one named (u16, wraps).
    answers_stale : first answers to a sample older than the newest sent (u16, wraps).
    answers_reordered : COMMANDs naming a sample older than the previous one's (u16).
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
    """CAN's RigTiming (rig -> host): the pairing figures serial STATUS carries itself.

    Attributes are those of :class:`StatusMsg` of the same names; the counters are
    modulo 256 on CAN.
    """

    s2c_us: int
    sample_age_us: int
    answers_duplicate: int
    answers_stale: int
    answers_reordered: int


class ConfigMsg(NamedTuple):
    """CONFIG, host -> rig: the rig's settings (sent at open, acknowledged in STATUS).

    Attributes
    ----------
    seq : host config counter (u32).
    watchdog_ms : the watchdog time the rig enforces from now on, ms
        (:data:`WATCHDOG_MS_MIN` .. :data:`WATCHDOG_MS_MAX`).
    flags : reserved, 0.
    """

    seq: int
    watchdog_ms: int
    flags: int


Message = SampleMsg | CommandMsg | StatusMsg | ConfigMsg | TimingMsg


# --------------------------------------------------------------------------- scaling


def volts_to_raw(v: float) -> int:
    """Fixed-point voltage (LSB 0.5 mV) for ``v`` volts.

    Raises
    ------
    ValueError
        If ``v`` is NaN or outside +-:data:`VOLT_MAX_V`.
    """
    if not -VOLT_MAX_V <= v <= VOLT_MAX_V:  # also catches NaN
        raise ValueError(f"voltage {v!r} V outside the wire range +-{VOLT_MAX_V} V")
    return round(v / VOLT_LSB_V)


def clip_volts(v: float) -> float:
    """Clip ``v`` to the wire range (NaN becomes 0.0); for senders that must not fail."""
    if math.isnan(v):
        return 0.0
    return min(VOLT_MAX_V, max(-VOLT_MAX_V, v))


# --------------------------------------------------------------------------- CRCs


def _make_crc16_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


#: CRC-16/CCITT-FALSE lookup table (poly 0x1021, MSB first).
CRC16_TABLE = _make_crc16_table()


def crc16_table(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE, table-driven (the reference a firmware ports).

    ``crc16_table(b"123456789") == 0x29B1``.
    """
    table = CRC16_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE of ``data``, computed in C by :func:`binascii.crc_hqx`."""
    return binascii.crc_hqx(data, 0xFFFF)


def _make_crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) if crc & 0x80 else (crc << 1)
        table.append(crc & 0xFF)
    return tuple(table)


#: CRC-8/SAE-J1850 lookup table (poly 0x1D, MSB first), as in AUTOSAR E2E profile 1.
CRC8_TABLE = _make_crc8_table()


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
    i = 0
    o = 0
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


def encode_config(seq: int, watchdog_ms: int) -> bytes:
    """One CONFIG frame with its delimiter (``seq`` modulo 2**32).

    Raises
    ------
    ValueError
        If ``watchdog_ms`` is outside :data:`WATCHDOG_MS_MIN` .. :data:`WATCHDOG_MS_MAX`.
    """
    if not WATCHDOG_MS_MIN <= watchdog_ms <= WATCHDOG_MS_MAX:
        raise ValueError(f"watchdog_ms={watchdog_ms} outside {WATCHDOG_MS_MIN}.."
                         f"{WATCHDOG_MS_MAX}")
    return _frame(TYPE_CONFIG, CONFIG_BODY.pack(seq & 0xFFFFFFFF, watchdog_ms, 0))


def encode(msg: Message) -> bytes:
    """Encode any message tuple into one serial frame."""
    if isinstance(msg, SampleMsg):
        return encode_sample(msg.seq, msg.t_us, msg.y_v, msg.u_applied_v, msg.flags)
    if isinstance(msg, CommandMsg):
        return encode_command(msg.seq, msg.u_v, msg.flags, msg.sample_seq)
    if isinstance(msg, ConfigMsg):
        return encode_config(msg.seq, msg.watchdog_ms)
    if isinstance(msg, TimingMsg):
        raise TypeError("TimingMsg is CAN's RigTiming; serial STATUS carries its fields")
    return encode_status(msg)


# --------------------------------------------------------------------------- decoding


class StreamDecoder:
    """Streaming serial decoder: feed bytes in any chunking, get valid messages.

    Never raises on any input. Every rejected frame is counted once in
    :attr:`rejected` by its first failing check, in this order: ``bad_cobs``,
    ``bad_length`` (shorter than a header + CRC, longer than any message, or not the
    exact length of its type), ``bad_crc``, ``bad_version``, ``unknown_type``,
    ``bad_field`` (voltage outside +-10 V or a reserved flag bit set). Empty frames
    (two delimiters in a row) are not errors and are not counted. A frame that passes
    its CRC but carries another version sets :attr:`other_version` (a peer of another
    protocol version, for the host's message).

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

    @property
    def frames_bad(self) -> int:
        """Total rejected frames."""
        return sum(self.rejected.values())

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
            msg = self._decode_frame(n, quiet)
            if msg is not None:
                yield msg

    def _decode_frame(self, n: int, quiet: bool = False) -> Message | None:
        """Decode the frame in the buffer; count a rejection unless ``quiet``."""
        result = self._check_frame(n)
        if isinstance(result, str):
            if not quiet:
                self.rejected[result] += 1
            return None
        self.frames_ok += 1
        return result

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

    def counters(self) -> dict[str, int]:
        """``frames_ok`` and one ``rejected_<reason>`` entry per reason."""
        out = {"frames_ok": self.frames_ok}
        for k, v in self.rejected.items():
            out[f"rejected_{k}"] = v
        return out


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
