"""CAN backend: the serial protocol's messages as classic CAN frames, over python-can.

The frames (IDs, 8-byte layouts, rolling counters, CRC-8 over identifier and data) are
specified in ``docs/serial-protocol.md``, section 6, and ``docs/maglev.dbc``. The backend
never parses the DBC: the layouts are precompiled :class:`struct.Struct` objects, which
``tests/test_can.py`` checks against the DBC with cantools.

Routes (``can://INTERFACE/CHANNEL?node_id=N``): ``socketcan`` for a real adapter (or
``vcan``), ``virtual`` within one process, and ``udp_multicast/GROUP[:PORT]`` between
processes (and hosts of one LAN) without SocketCAN: python-can's multicast bus (needs
``msgpack``, python-can's ``multicast`` extra), one datagram per frame on the IP multicast
group ``GROUP``, port ``PORT`` (python-can's 43113 when absent; ``[GROUP6]:PORT`` for an
IPv6 group). On Linux every bus on one port hears every group joined on that port, so two
rigs on one machine need two ports, not only two groups (:func:`open_bus`).

One piece (over 450 lines): the frame codec and the bus backend speak the same six frames
and are tested against the DBC together.
"""

from __future__ import annotations

import contextlib
import struct
import time
from typing import Any

import can

from hal.base import HalDependencyError, HalOpenError, HalReadError, HalWriteError, NowNs
from hal.lock import LockFile
from hal.protocol import (
    CMD_FLAGS_MASK,
    CRC8_TABLE,
    PROTOCOL_VERSION,
    RIG_FLAGS_MASK,
    SAFE_U_V,
    VOLT_LSB_V,
    VOLT_MAX_RAW,
    WATCHDOG_MS_MAX,
    WATCHDOG_MS_MIN,
    CommandMsg,
    ConfigMsg,
    Message,
    Rejections,
    SampleMsg,
    StatusMsg,
    TimingMsg,
    checked_watchdog_ms,
    crc8,
    volts_to_raw,
)
from hal.rig_link import RigLink

#: CANopen's predefined connection set (CiA 301: NMT, SYNC/EMCY, TIME, four TPDOs and
#: RPDOs, SDO, NMT error control, and LSS of CiA 305) and CiA 301's restricted CAN-IDs,
#: as inclusive ranges (with each range's unused node-0 ID): the rig's IDs avoid all of them.
CANOPEN_IDS = (
    (0x000, 0x0FF), (0x100, 0x180), (0x181, 0x57F), (0x580, 0x5FF), (0x600, 0x67F),
    (0x6E0, 0x6FF), (0x700, 0x77F), (0x780, 0x7FF),
)
#: First ID of node 1's block; node ``n``'s block starts ``NODE_ID_STRIDE * (n - 1)`` later.
ID_BASE = 0x680
NODE_ID_STRIDE = 8
#: Valid node IDs: their blocks fill 0x680..0x6DF.
NODE_ID_RANGE = range(1, 13)
DLC = 8


def canopen_collision(can_id: int) -> bool:
    """Whether ``can_id`` is one of :data:`CANOPEN_IDS` (or not an 11-bit ID at all)."""
    return not 0 <= can_id <= 0x7FF or any(lo <= can_id <= hi for lo, hi in CANOPEN_IDS)


#: y_v, u_applied_v, flags, seq, crc
SAMPLE_FRAME = struct.Struct("<hhBHB")
#: u_v, flags, sample_seq, seq, crc
COMMAND_FRAME = struct.Struct("<hBHHB")
#: fw_major, fw_minor, flags, protocol_version, watchdog_trips, frames_bad, counter, crc
STATUS_FRAME = struct.Struct("<BBBBBBBB")
#: watchdog_ms, flags, reserved, seq, crc (HostConfig and RigConfig)
CONFIG_FRAME = struct.Struct("<HBHHB")
#: s2c_us, sample_age_us, answers_duplicate, answers_stale, answers_reordered, crc
TIMING_FRAME = struct.Struct("<HHBBBB")

def open_bus(interface: str, channel: str, bitrate: int | None = None) -> can.BusABC:
    """``can.Bus`` of ``interface``/``channel`` (python-can's own configuration files
    ignored); a ``udp_multicast`` channel ``GROUP:PORT`` (``[GROUP6]:PORT``) also sets
    the bus's UDP port. Raises what ``can.Bus`` raises (``ValueError`` for a bad port)."""
    kwargs: dict[str, Any] = {} if bitrate is None else {"bitrate": bitrate}
    if interface == "udp_multicast":
        group, port = channel, ""
        if channel.startswith("["):
            group, _, port = channel[1:].partition("]")
            port = port.removeprefix(":")
        elif channel.count(":") == 1:
            group, _, port = channel.partition(":")
        if port:
            if not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"udp_multicast channel {channel!r}: port {port!r} is not"
                                 " 1..65535")
            kwargs["port"] = int(port)
        channel = group
    return can.Bus(channel=channel, interface=interface, ignore_config=True, **kwargs)


#: Rejection reasons counted by :class:`CanCodec` (frames with one of its IDs).
CAN_REJECT_REASONS = ("bad_frame", "bad_length", "bad_crc", "bad_version", "bad_field")


class CanCodec(Rejections):
    """Encode and decode the six frames of one node; counts every rejection.

    :meth:`decode` never raises. Frames with another node's or a foreign ID are counted
    in :attr:`ignored`; frames with one of its IDs that fail a check in :attr:`rejected`
    by reason (:data:`CAN_REJECT_REASONS`, docs/serial-protocol.md, section 6).

    Parameters
    ----------
    node_id : 1..12; the node's block of frame IDs starts at
        ``ID_BASE + NODE_ID_STRIDE * (node_id - 1)``.
    """

    def __init__(self, node_id: int = 1) -> None:
        if node_id not in NODE_ID_RANGE:
            raise ValueError(
                f"CAN node_id {node_id} outside {NODE_ID_RANGE.start}..{NODE_ID_RANGE.stop - 1}"
                f" (the IDs 0x{ID_BASE:03x}.. of nodes beyond would collide with CANopen's)")
        self.node_id = node_id
        base = ID_BASE + NODE_ID_STRIDE * (node_id - 1)
        # offsets 0..5 in the block (section 6); config/config_ack: HostConfig/RigConfig
        (self.sample_id, self.command_id, self.config_id, self.config_ack_id, self.status_id,
         self.timing_id) = range(base, base + 6)
        # CRC state after the two identifier bytes (before the final XOR), per frame ID.
        self._crc0 = {i: crc8(i.to_bytes(2, "little")) ^ 0xFF for i in range(base, base + 6)}
        #: The ProtocolVersion of the newest CRC-valid RigStatus of another version.
        self.other_version: int | None = None
        self.frames_ok = 0
        self.ignored = 0
        self.rejected: dict[str, int] = dict.fromkeys(CAN_REJECT_REASONS, 0)

    def crc(self, arbitration_id: int, data7: bytes | bytearray) -> int:
        """CRC-8 of a frame: ID (2 bytes LE) then data bytes 0..6."""
        crc = self._crc0.get(arbitration_id)
        if crc is None:
            crc = crc8(arbitration_id.to_bytes(2, "little")) ^ 0xFF
        table = CRC8_TABLE
        for i in range(7):
            crc = table[crc ^ data7[i]]
        return crc ^ 0xFF

    def _seal(self, arbitration_id: int, layout: struct.Struct, *fields: int) -> bytes:
        """The 8 data bytes of ``fields`` packed by ``layout``, its CRC in byte 7."""
        body = bytearray(8)
        layout.pack_into(body, 0, *fields, 0)
        body[7] = self.crc(arbitration_id, body)
        return bytes(body)

    # ----------------------------------------------------------------- encoding
    def encode_sample(self, seq: int, y_v: float, u_applied_v: float, flags: int) -> bytes:
        """RigSample data bytes (``seq`` modulo 2**16; voltages within +-10 V)."""
        return self._seal(self.sample_id, SAMPLE_FRAME, volts_to_raw(y_v),
                          volts_to_raw(u_applied_v), flags & 0xFF, seq & 0xFFFF)

    def encode_command(self, seq: int, u_v: float, flags: int, sample_seq: int = 0) -> bytes:
        """HostCommand data bytes (``seq`` and ``sample_seq``, the RigSample answered,
        modulo 2**16; ``u_v`` within +-10 V)."""
        return self._seal(self.command_id, COMMAND_FRAME, volts_to_raw(u_v), flags & 0xFF,
                          sample_seq & 0xFFFF, seq & 0xFFFF)

    def encode_status(self, msg: StatusMsg) -> bytes:
        """RigStatus data bytes (counters modulo 2**8)."""
        return self._seal(self.status_id, STATUS_FRAME, msg.fw_major & 0xFF,
                          msg.fw_minor & 0xFF, msg.flags & 0xFF, PROTOCOL_VERSION,
                          msg.watchdog_trips & 0xFF, msg.frames_bad & 0xFF, msg.seq & 0xFF)

    def encode_timing(self, msg: StatusMsg | TimingMsg) -> bytes:
        """RigTiming data bytes: the pairing figures of ``msg`` (us saturated at 65535,
        counters modulo 2**8)."""
        return self._seal(self.timing_id, TIMING_FRAME, min(msg.s2c_us, 0xFFFF),
                          min(msg.sample_age_us, 0xFFFF), msg.answers_duplicate & 0xFF,
                          msg.answers_stale & 0xFF, msg.answers_reordered & 0xFF)

    def encode_config(self, seq: int, watchdog_ms: int, ack: bool = False) -> bytes:
        """HostConfig (or, with ``ack``, RigConfig) data bytes (``seq`` modulo 2**16;
        ValueError as :func:`hal.protocol.checked_watchdog_ms`)."""
        return self._seal(self.config_ack_id if ack else self.config_id, CONFIG_FRAME,
                          checked_watchdog_ms(watchdog_ms), 0, 0, seq & 0xFFFF)

    # ----------------------------------------------------------------- decoding
    def decode(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
    ) -> Message | None:
        """The message in one frame, or ``None`` (ignored or rejected, and counted)."""
        if arbitration_id not in self._crc0:
            self.ignored += 1
            return None
        if is_extended_id or is_remote_frame or is_error_frame:
            self.rejected["bad_frame"] += 1
            return None
        if len(data) != DLC:
            self.rejected["bad_length"] += 1
            return None
        if self.crc(arbitration_id, data) != data[7]:
            self.rejected["bad_crc"] += 1
            return None
        if arbitration_id == self.sample_id:
            y_raw, u_raw, flags, seq, _ = SAMPLE_FRAME.unpack_from(data)
            if (
                -VOLT_MAX_RAW <= y_raw <= VOLT_MAX_RAW
                and -VOLT_MAX_RAW <= u_raw <= VOLT_MAX_RAW
                and not flags & ~RIG_FLAGS_MASK
            ):
                self.frames_ok += 1
                return SampleMsg(seq, 0, y_raw * VOLT_LSB_V, u_raw * VOLT_LSB_V, flags)
        elif arbitration_id == self.command_id:
            u_raw, flags, sample_seq, seq, _ = COMMAND_FRAME.unpack_from(data)
            if -VOLT_MAX_RAW <= u_raw <= VOLT_MAX_RAW and not flags & ~CMD_FLAGS_MASK:
                self.frames_ok += 1
                return CommandMsg(seq, u_raw * VOLT_LSB_V, flags, sample_seq)
        elif arbitration_id in (self.config_id, self.config_ack_id):
            watchdog_ms, flags, reserved, seq, _ = CONFIG_FRAME.unpack_from(data)
            if WATCHDOG_MS_MIN <= watchdog_ms <= WATCHDOG_MS_MAX and not flags and not reserved:
                self.frames_ok += 1
                return ConfigMsg(seq, watchdog_ms, 0)
        elif arbitration_id == self.timing_id:
            self.frames_ok += 1
            return TimingMsg._make(TIMING_FRAME.unpack_from(data)[:5])
        else:
            fw_major, fw_minor, flags, version, trips, bad, counter, _ = (
                STATUS_FRAME.unpack_from(data)
            )
            if version != PROTOCOL_VERSION:
                self.other_version = version
                self.rejected["bad_version"] += 1
                return None
            if not flags & ~RIG_FLAGS_MASK:
                self.frames_ok += 1
                return StatusMsg(counter, 0, fw_major, fw_minor, flags, 0, trips, 0, bad, 0)
        self.rejected["bad_field"] += 1
        return None

    def decode_message(self, msg: can.Message) -> Message | None:
        """:meth:`decode` applied to a python-can message."""
        return self.decode(
            msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
            msg.is_error_frame,
        )

    def counters(self) -> dict[str, int]:
        """``frames_ok``, one ``rejected_<reason>`` per reason, and ``ignored``."""
        return {**super().counters(), "ignored": self.ignored}


class CanRig(RigLink):
    """The rig over a CAN bus (python-can), speaking :class:`CanCodec` frames (shared
    logic: :class:`~hal.rig_link.RigLink`).

    The parameters are the ``[hal.can]`` keys (the session passes the section itself), plus
    ``now_ns``.

    Parameters
    ----------
    interface : python-can interface name (``"socketcan"``, ``"virtual"``,
        ``"udp_multicast"``, ``"pcan"``, ...).
    channel : python-can channel (``"can0"``, a virtual channel name, a serial URL, a
        multicast ``GROUP[:PORT]``: :func:`open_bus`).
    bitrate : bus bit rate in bit/s, or ``None`` to leave it to the interface.
    node_id : rig node ID, 1..12.
    read_timeout_s : longest :meth:`read` waits for a new sample when none is queued
        (0: poll, never block).
    listen_s : how long :meth:`open` listens for another host's HostCommand frames on the
        node (any: :class:`~hal.base.HalOpenError`, after the node's lock file;
        docs/faults.md). A HostCommand frame for the node that this daemon did not send,
        seen while it runs, is a fault (``another host is commanding node N``) at the next
        :meth:`read`.
    now_ns : clock for :attr:`Sample.t_ns` (the host's receive time).
    rig_watchdog_s : watchdog time sent to the rig in a HostConfig at open (s; ``None``:
        the rig keeps its own).
    """

    name = "can"
    status_carries_watchdog = False

    def __init__(
        self,
        interface: str,
        channel: str,
        bitrate: int | None,
        *,
        node_id: int,
        read_timeout_s: float,
        listen_s: float,
        now_ns: NowNs = time.monotonic_ns,
        rig_watchdog_s: float | None = None,
    ) -> None:
        if read_timeout_s < 0 or listen_s < 0:
            raise ValueError(f"read_timeout_s={read_timeout_s}, listen_s={listen_s} must be"
                             " >= 0")
        super().__init__(16, now_ns, rig_watchdog_s)
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.read_timeout_s = read_timeout_s
        self.listen_s = listen_s
        self.codec = CanCodec(node_id)
        self._lock = LockFile(f"can-{interface}-{channel}-node{node_id}")
        self._bus: can.BusABC | None = None
        self._cfg_seq = 0
        self._tx = can.Message(
            arbitration_id=self.codec.command_id, is_extended_id=False, data=bytearray(8)
        )
        #: The data of the last four commands sent (by seq % 4): a command frame on the bus
        #: that is none of them is another host's.
        self._sent_data: list[bytes] = [b""] * 4
        self._foreign_commands = 0

    def __repr__(self) -> str:
        return f"CanRig({self.interface}/{self.channel}, node {self.codec.node_id})"

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Open the bus and filter it to this node's rig frames."""
        if self._bus is not None:
            return
        where = f"{self.interface}/{self.channel}"
        self._lock.acquire(f"CAN node {self.codec.node_id} on {where}")
        try:
            self._open_bus(where)
        except BaseException:
            self._lock.release()
            raise

    def _open_bus(self, where: str) -> None:
        try:
            bus = open_bus(self.interface, self.channel, self.bitrate)
        except (NotImplementedError, ImportError) as e:
            # Unknown interface name, or its vendor module/driver is missing.
            known = ", ".join(sorted(can.VALID_INTERFACES))
            raise HalDependencyError(
                f"can: interface {self.interface!r} is not available here ({e}); install the "
                f"interface's driver or Python package (python-can interfaces: {known})"
            ) from e
        except Exception as e:
            raise HalOpenError(f"can: cannot open bus {where}: {e}") from e
        c = self.codec
        try:
            foreign = self._listen(bus)
            # the command ID too: another host's commands to the node (or, on a bus that
            # loops frames back, such as udp_multicast, this host's own: _take_frame)
            bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False}
                             for i in (c.sample_id, c.status_id, c.config_ack_id, c.timing_id,
                                       c.command_id)])
        except Exception as e:
            bus.shutdown()
            raise HalOpenError(f"can: cannot set filters on {where}: {e}") from e
        if foreign:
            bus.shutdown()
            raise HalOpenError(
                f"can: another host is commanding node {self.codec.node_id} on {where}"
                f" ({foreign} command frames on id 0x{self.codec.command_id:03x} within"
                f" {self.listen_s} s); refusing to start")
        self._bus = bus
        self.codec.other_version = None
        self._link_opened()

    def _listen(self, bus: can.BusABC) -> int:
        """Command frames for this node seen within ``listen_s`` (another host's)."""
        bus.set_filters([
            {"can_id": self.codec.command_id, "can_mask": 0x7FF, "extended": False}])
        seen = 0
        deadline = time.monotonic() + self.listen_s
        while (remaining := deadline - time.monotonic()) > 0.0:
            msg = bus.recv(remaining)
            if msg is not None and msg.arbitration_id == self.codec.command_id:
                seen += 1
        return seen

    def close(self) -> None:
        """Send a disarm command (best effort), shut the bus down, drop the lock.
        Idempotent."""
        bus = self._bus
        if bus is None:
            return
        self._bus = None
        try:
            self._cmd_seq += 1
            self._tx.data[:] = self.codec.encode_command(self._cmd_seq, SAFE_U_V, 0, 0)
            bus.send(self._tx, timeout=0.01)
        except Exception:
            pass
        with contextlib.suppress(Exception):
            bus.shutdown()
        self._lock.release()

    # ------------------------------------------------------------------ real time
    def _receive(self) -> None:
        """:meth:`RigLink.read`'s transport: drain the bus, wait for a sample if asked."""
        self._rx(0.0, self.read_timeout_s)

    def _wait_rx(self, timeout_s: float) -> None:
        """:meth:`RigLink.wait_sample`'s transport: wait for a frame, then drain."""
        self._rx(max(0.0, timeout_s), 0.0)

    def _rx(self, first_timeout_s: float, sample_wait_s: float) -> None:
        """Wait up to ``first_timeout_s`` for a frame, take every frame there, then wait
        up to ``sample_wait_s`` more for a sample if none came."""
        bus = self._bus
        if bus is None:
            raise HalReadError(f"can: read on {self.interface}/{self.channel} before open()")
        try:
            self._drain(bus, first_timeout_s)
            if not self._fresh and sample_wait_s > 0.0:
                deadline = time.monotonic() + sample_wait_s
                while not self._fresh and (remaining := deadline - time.monotonic()) > 0.0:
                    msg = bus.recv(remaining)
                    if msg is None:
                        break
                    self._take_frame(msg)
                self._drain(bus, 0.0)
        except Exception as e:  # CanError, or e.g. struct.error from a serial interface
            raise self._lost(f"read from {self.interface}/{self.channel} failed: {e}") from e

    def _take_frame(self, msg: can.Message) -> None:
        if msg.arbitration_id == self._tx.arbitration_id:
            data = msg.data
            sent = self._sent_data
            if not (data == sent[0] or data == sent[1] or data == sent[2] or data == sent[3]):
                self._foreign_commands += 1
                if not self._rig_fault:
                    self._rig_fault = (
                        f"another host is commanding node {self.codec.node_id} on"
                        f" {self.interface}/{self.channel} (a HostCommand frame this daemon"
                        f" did not send: {bytes(data).hex()})")
            return
        m = self.codec.decode_message(msg)
        if m is not None:
            self._take(m)

    def _drain(self, bus: Any, first_timeout_s: float) -> None:
        """Wait up to ``first_timeout_s`` for a frame, then take every frame already there."""
        msg = bus.recv(first_timeout_s)
        while msg is not None:
            self._take_frame(msg)
            msg = bus.recv(0.0)

    def _send_config(self, watchdog_ms: int) -> None:
        """One HostConfig frame (the rig's watchdog time); the rig answers with RigConfig."""
        bus = self._tx_bus()
        self._cfg_seq += 1
        msg = can.Message(arbitration_id=self.codec.config_id, is_extended_id=False,
                          data=self.codec.encode_config(self._cfg_seq, watchdog_ms))
        try:
            bus.send(msg)
        except Exception as e:
            raise self._lost(f"send on {self.interface}/{self.channel} failed: {e}") from e

    def _other_version(self) -> int | None:
        return self.codec.other_version

    def _tx_bus(self) -> Any:
        if self._bus is None:
            raise HalWriteError(f"can: write on {self.interface}/{self.channel} before open()")
        return self._bus

    def _send(self, u_v: float, flags: int, sample_seq: int) -> None:
        """:meth:`RigLink.write`'s transport: one HostCommand frame."""
        bus = self._tx_bus()
        self._cmd_seq += 1
        try:
            data = self.codec.encode_command(self._cmd_seq, u_v, flags, sample_seq)
        except ValueError as e:
            raise HalWriteError(f"can: cannot encode u_v={u_v!r}: {e}") from e
        self._tx.data[:] = data
        self._sent_data[self._cmd_seq & 3] = data
        try:
            bus.send(self._tx)
        except Exception as e:
            raise self._lost(f"write to {self.interface}/{self.channel} failed: {e}") from e

    # ------------------------------------------------------------------ extras
    def counters(self) -> dict[str, int]:
        """Codec counters plus samples, stale reads, lost/duplicate frames, commands sent,
        and command frames for the node that this daemon did not send."""
        out = self._add_rx_counters(self.codec.counters())
        out["commands_sent"] = self._n_commands
        out["foreign_commands"] = self._foreign_commands
        return out
