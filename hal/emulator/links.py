"""The emulator's transports (a pty with the serial protocol, a CAN bus) and frame faults."""

from __future__ import annotations

import contextlib
import os
import random
import select
import time
import tty
from collections import deque
from typing import Any

from hal.emulator.firmware import EmulatorOptions
from hal.protocol import (
    CommandMsg,
    ConfigMsg,
    SampleMsg,
    StatusMsg,
    StreamDecoder,
    encode_sample,
    encode_status,
)


class SerialPtyLink:
    """The serial protocol on a new pty pair; the host opens :attr:`path`."""

    seq_mask = 0xFFFFFFFF

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        # Raw mode before anyone writes: otherwise the line discipline echoes bytes back
        # and maps CR/LF. The emulator keeps the slave open so the master never reads EIO
        # while no host is connected.
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.description = f"PTY {self.path}"
        #: What ``maglev-rt run --device`` takes to connect to this rig.
        self.url = f"serial://{self.path}"
        self.decoder = StreamDecoder()
        self._closed = False

    def encode_sample(self, m: SampleMsg) -> bytes:
        return encode_sample(m.seq, m.t_us, m.y_v, m.u_applied_v, m.flags)

    def encode_status(self, m: StatusMsg) -> bytes:
        return encode_status(m)

    def encode_timing(self, m: StatusMsg) -> None:
        """No frame of its own on serial: STATUS carries the pairing report."""
        return None

    def corrupt(self, frame: bytes, rng: random.Random) -> bytes:
        buf = bytearray(frame)
        buf[rng.randrange(len(buf) - 1)] ^= rng.randrange(1, 256)  # never the delimiter
        return bytes(buf)

    def transmit(self, frame: bytes) -> None:
        with contextlib.suppress(BlockingIOError):  # nobody reads: the pty buffer is full
            os.write(self.master, frame)  # a short write: the host counts a bad frame

    def config_ack(self, seq: int, watchdog_ms: int) -> None:
        """No answer frame on serial: STATUS ``watchdog_ms`` is the acknowledgement."""
        return None

    def receive(self, timeout_s: float) -> list[CommandMsg | ConfigMsg]:
        ready, _, _ = select.select([self.master], [], [], max(0.0, timeout_s))
        if not ready:
            return []
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            time.sleep(min(timeout_s, 0.001))
            return []
        return [m for m in self.decoder.feed(data) if isinstance(m, (CommandMsg, ConfigMsg))]

    @property
    def frames_bad(self) -> int:
        return self.decoder.frames_bad

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class CanBusLink:
    """The CAN frames of :mod:`hal.can` on a python-can bus, as the rig node."""

    seq_mask = 0xFFFF

    def __init__(self, interface: str, channel: str, bitrate: int | None = None,
                 node_id: int = 1) -> None:
        import can

        from hal.can import CanCodec, open_bus

        self._can = can
        self.codec = CanCodec(node_id)
        self.bus = open_bus(interface, channel, bitrate)
        self.bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False}
                              for i in (self.codec.command_id, self.codec.config_id)])
        self.description = f"CAN {interface}/{channel} node {node_id}"
        self.url = f"can://{interface}/{channel}?node_id={node_id}"
        self._closed = False

    def encode_sample(self, m: SampleMsg) -> tuple[int, bytes]:
        return self.codec.sample_id, self.codec.encode_sample(m.seq, m.y_v, m.u_applied_v, m.flags)

    def encode_status(self, m: StatusMsg) -> tuple[int, bytes]:
        return self.codec.status_id, self.codec.encode_status(m)

    def encode_timing(self, m: StatusMsg) -> tuple[int, bytes]:
        """RigTiming, sent after each RigStatus: the pairing report RigStatus has no room for."""
        return self.codec.timing_id, self.codec.encode_timing(m)

    def corrupt(self, frame: tuple[int, bytes], rng: random.Random) -> tuple[int, bytes]:
        buf = bytearray(frame[1])
        buf[rng.randrange(len(buf))] ^= rng.randrange(1, 256)
        return frame[0], bytes(buf)

    def transmit(self, frame: tuple[int, bytes]) -> None:
        msg = self._can.Message(arbitration_id=frame[0], is_extended_id=False, data=frame[1])
        with contextlib.suppress(self._can.CanError):  # a full bus: the frame is lost
            self.bus.send(msg)

    def config_ack(self, seq: int, watchdog_ms: int) -> tuple[int, bytes]:
        """The RigConfig frame answering a HostConfig (CAN's STATUS has no room for it)."""
        return self.codec.config_ack_id, self.codec.encode_config(seq, watchdog_ms, ack=True)

    def receive(self, timeout_s: float) -> list[CommandMsg | ConfigMsg]:
        out: list[CommandMsg | ConfigMsg] = []
        msg = self.bus.recv(max(0.0, timeout_s))
        while msg is not None:
            m = self.codec.decode_message(msg)
            if isinstance(m, (CommandMsg, ConfigMsg)):
                out.append(m)
            msg = self.bus.recv(0.0)
        return out

    @property
    def frames_bad(self) -> int:
        return self.codec.frames_bad

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self.bus.shutdown()


#: A transport of the emulator: encodes, corrupts, sends frames, receives commands.
Link = SerialPtyLink | CanBusLink


class FaultyTx:
    """Outgoing frames through the fault knobs: drop, corrupt, delay."""

    def __init__(self, link: Link, opts: EmulatorOptions, rng: random.Random) -> None:
        self.link = link
        self.rng = rng
        self.drop_rate = opts.drop_rate
        self.corrupt_rate = opts.corrupt_rate
        self.delay_ns = round(opts.delay_s * 1e9)
        self.queue: deque[tuple[int, Any]] = deque()
        self.dropped = 0
        self.corrupted = 0

    def submit(self, frame: Any, now_ns: int) -> None:
        if self.drop_rate and self.rng.random() < self.drop_rate:
            self.dropped += 1
            return
        if self.corrupt_rate and self.rng.random() < self.corrupt_rate:
            frame = self.link.corrupt(frame, self.rng)
            self.corrupted += 1
        if self.delay_ns:
            self.queue.append((now_ns + self.delay_ns, frame))
        else:
            self.link.transmit(frame)

    def flush(self, now_ns: int) -> int | None:
        """Send the delayed frames that are due; return when the next one is (or None)."""
        q = self.queue
        while q and q[0][0] <= now_ns:
            self.link.transmit(q.popleft()[1])
        return q[0][0] if q else None
