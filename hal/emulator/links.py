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

from hal.emulator.firmware import LINK_MODELS, EmulatorOptions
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


#: User bytes per FTDI USB packet (64 bytes, 2 of them modem status: FTDI AN232B-04).
FTDI_PACKET = 62
#: Full packets that complete Linux ftdi_sio's 512-byte read URB (a short packet, the
#: latency timer's, completes it earlier).
URB_PACKETS = 512 // 64
#: A USB full-speed frame, ns (a CDC device's bulk IN data waits for the next one).
USB_FRAME_NS = 1_000_000


class LinkModel:
    """The rig -> host byte stream of a real link (``--link``; host -> rig is not modelled:
    the host's writes reach the rig at once).

    * ``ideal``: every frame at once (a pty).
    * ``uart``: bytes leave at the line rate, 10 bits a byte (8N1) at ``baudrate``.
    * ``ftdi16``, ``ftdi1``: the UART into an FTDI chip, which sends a full USB packet
      when it holds :data:`FTDI_PACKET` bytes and a short one (whatever it holds, maybe
      nothing) when its latency timer (16 ms by default, 1 ms set low) expires, the timer
      counting from the last packet sent (FTDI AN232B-04, "Small amounts of data and end
      of buffer conditions"); Linux's ``ftdi_sio`` reads into a 512-byte URB, which
      reaches the tty when a short packet ends it or :data:`URB_PACKETS` full ones fill
      it. So at 16 ms, a stream that fills a packet in less than 16 ms (the rig's: four
      frames in 15 ms) reaches the host in bursts 16 to 62 ms apart.
    * ``usb-fs``: a USB CDC device (no UART): data written goes out on the next 1 ms
      USB full-speed frame.

    :meth:`put` queues a frame written at ``now``; :meth:`take` returns the bytes the host
    receives by ``now`` and when the next ones are due (``None``: nothing queued).
    """

    def __init__(self, kind: str, baudrate: int, t0_ns: int) -> None:
        if kind not in LINK_MODELS:
            raise ValueError(f"link {kind!r}: expected one of {', '.join(LINK_MODELS)}")
        self.kind = kind
        self.byte_ns = 0.0 if kind in ("ideal", "usb-fs") else 10e9 / baudrate
        self.latency_ns = {"ftdi16": 16_000_000, "ftdi1": 1_000_000}.get(kind, 0)
        self._t0 = t0_ns
        self._line: deque[list[Any]] = deque()  # [start_ns, bytes, bytes already out]
        self._line_free = float(t0_ns)
        self._chip = bytearray()  # FTDI: bytes in its buffer; usb-fs: awaiting a frame
        self._last_send = t0_ns
        self._usb_due = t0_ns
        self._urb = bytearray()  # FTDI: packets in the host's pending read URB
        self._packets = 0
        #: Releases to the host (USB packets or frames with data; uart: drains).
        self.releases = 0

    def put(self, frame: bytes, now_ns: int) -> None:
        """A frame the rig writes at ``now_ns``."""
        if self.byte_ns:
            start = max(float(now_ns), self._line_free)
            self._line_free = start + len(frame) * self.byte_ns
            self._line.append([start, frame, 0])
        else:
            if not self._chip:  # usb-fs: out on the next frame
                self._usb_due = self._t0 + ((now_ns - self._t0) // USB_FRAME_NS + 1) * USB_FRAME_NS
            self._chip += frame

    def _uart(self, now_ns: int) -> bytes:
        """The bytes the line has delivered by ``now_ns`` (whole bytes)."""
        out = bytearray()
        while self._line:
            seg = self._line[0]
            n = min(len(seg[1]), int((now_ns - seg[0]) // self.byte_ns))
            if n > seg[2]:
                out += seg[1][seg[2]:n]
                seg[2] = n
            if n < len(seg[1]):
                break
            self._line.popleft()
        return bytes(out)

    def _full_at(self) -> float | None:
        """When the FTDI buffer reaches a packet's worth from the bytes on the line."""
        need = FTDI_PACKET - len(self._chip)
        for start, frame, done in self._line:
            left = len(frame) - done
            if left >= need:
                return start + (done + need) * self.byte_ns
            need -= left
        return None

    def take(self, now_ns: int) -> tuple[bytes, int | None]:
        """The bytes released to the host by ``now_ns``, and when the next are due."""
        if self.kind == "ideal":
            out, self._chip = bytes(self._chip), bytearray()
            return out, None
        if self.kind == "usb-fs":
            if not self._chip or now_ns < self._usb_due:
                return b"", (self._usb_due if self._chip else None)
            out, self._chip = bytes(self._chip), bytearray()
            self.releases += 1
            return out, None
        arrived = self._uart(now_ns)
        if not self.latency_ns:  # uart: bytes as they arrive
            if arrived:
                self.releases += 1
            nxt = self._line[0] if self._line else None
            return arrived, (None if nxt is None
                             else int(nxt[0] + len(nxt[1]) * self.byte_ns) + 1)
        self._chip += arrived
        while len(self._chip) >= FTDI_PACKET:  # a full packet goes at once, timer restarts
            self._urb += self._chip[:FTDI_PACKET]
            del self._chip[:FTDI_PACKET]
            self._last_send = now_ns
            self._packets += 1
        expiry = self._last_send + self.latency_ns
        short = now_ns >= expiry
        if short:  # the timer ran out: a short packet with whatever is held (maybe none)
            self._urb += self._chip
            self._chip.clear()
            self._last_send = expiry + (now_ns - expiry) // self.latency_ns * self.latency_ns
            expiry = self._last_send + self.latency_ns
        out = b""
        if self._urb and (short or self._packets >= URB_PACKETS):  # the read URB completes
            out, self._urb, self._packets = bytes(self._urb), bytearray(), 0
            self.releases += 1
        full = self._full_at()
        due = None if not (self._chip or self._line or self._urb) else (
            expiry if full is None else min(expiry, int(full) + 1))
        return out, due


class FaultyTx:
    """Outgoing frames through the fault knobs (drop, corrupt, delay), then the link model."""

    def __init__(self, link: Link, opts: EmulatorOptions, rng: random.Random,
                 t0_ns: int = 0) -> None:
        self.link = link
        self.rng = rng
        self.drop_rate = opts.drop_rate
        self.corrupt_rate = opts.corrupt_rate
        self.delay_ns = round(opts.delay_s * 1e9)
        self.queue: deque[tuple[int, Any]] = deque()
        self.dropped = 0
        self.corrupted = 0
        #: The rig -> host byte stream (serial only; ``None``: ideal).
        self._pty = link if isinstance(link, SerialPtyLink) else None
        self.model = (LinkModel(opts.link, opts.baudrate, t0_ns)
                      if opts.link != "ideal" and self._pty is not None else None)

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
            self._send(frame, now_ns)

    def _send(self, frame: Any, now_ns: int) -> None:
        if self.model is None:
            self.link.transmit(frame)
        else:
            self.model.put(frame, now_ns)

    def flush(self, now_ns: int) -> int | None:
        """Send the delayed frames that are due and the bytes the link model releases;
        return when the next are due (or None)."""
        q = self.queue
        while q and q[0][0] <= now_ns:
            self._send(q.popleft()[1], now_ns)
        due = q[0][0] if q else None
        if self.model is not None and self._pty is not None:
            out, model_due = self.model.take(now_ns)
            if out:
                self._pty.transmit(out)
            if model_due is not None:
                due = model_due if due is None else min(due, model_due)
        return due
