"""Serial backend: the rig's microcontroller over a UART, USB CDC or pty (pyserial).

The wire format is :mod:`hal.protocol` (``docs/serial-protocol.md``, section 2), the
behaviour above it :class:`~hal.rig_link.RigLink`'s. ``port`` is anything
:func:`serial.serial_for_url` accepts: a device path (``/dev/ttyACM0``, a pty slave such
as ``/dev/pts/5``) or a URL (``loop://`` echoes the host's own writes back: framing
tests only). A local tty is read and written through its non-blocking descriptor, one
syscall per drain; URL ports go through pyserial. :meth:`SerialRig.close` sends a disarm
COMMAND (best effort) so the rig goes safe at once instead of after its watchdog time.

Exclusive access (docs/faults.md): a local tty is opened with pyserial's ``exclusive=True``
(an advisory ``flock``: a second daemon fails with "in use" before it sends anything) and
marked ``TIOCEXCL`` (other opens are refused to processes without ``CAP_SYS_ADMIN``) until
``close``. pyserial failures become :class:`~hal.base.HalOpenError`,
:class:`~hal.base.HalLinkLostError` (a read or write of the open port failed: the peer
hung up, the cable is out) or :class:`~hal.base.HalWriteError` (a write timed out), with
the port in the message.

At open a local tty is probed (:func:`hal.serial_probe.probe_port`: driver, latency timer
set to 1 ms, ``ASYNC_LOW_LATENCY``); a latency timer left above 1 ms is refused or warned
about, as ``low_latency`` says, with the command that fixes it; what was found is in
:meth:`SerialRig.counters`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import select
import termios
import time
from typing import Any

import serial

from hal.base import HalOpenError, HalReadError, HalWriteError, NowNs
from hal.protocol import SAFE_U_V, StreamDecoder, encode_command, encode_config
from hal.rig_link import RigLink
from hal.serial_probe import LOW_LATENCY_CHOICES, PortInfo, probe_port

_READ_CHUNK = 4096
_log = logging.getLogger(__name__)

class SerialRig(RigLink):
    """The rig over a serial link speaking :mod:`hal.protocol` (shared logic: :class:`RigLink`).

    The parameters are the ``[hal.serial]`` keys (the session passes the section itself), plus
    ``now_ns``.

    Parameters
    ----------
    port : device path or pyserial URL (``/dev/ttyACM0``, ``/dev/pts/5``, ``loop://``).
    baudrate : line rate in bit/s (a pty or USB CDC ignores it).
    read_timeout_s : longest :meth:`read` waits for a sample when none is queued
        (0: poll, never block).
    write_timeout_s : longest :meth:`write` may block on a full output buffer.
    now_ns : clock for :attr:`Sample.t_ns` (the host's receive time).
    rig_watchdog_s : watchdog time sent to the rig in a CONFIG at open (s; ``None``: the
        rig keeps its own).
    low_latency : a latency timer left above 1 ms at open (:func:`probe_port`):
        ``"require"`` refuses to open (:class:`~hal.base.HalOpenError` naming the fix),
        ``"warn"`` logs the same message and goes on, ``"ignore"`` does not probe.
    sysfs_root : where sysfs is (tests; default :data:`hal.serial_probe.SYSFS_ROOT`).
    """

    name = "serial"

    def __init__(
        self,
        port: str,
        baudrate: int,
        *,
        read_timeout_s: float,
        write_timeout_s: float,
        now_ns: NowNs = time.monotonic_ns,
        rig_watchdog_s: float | None = None,
        low_latency: str = "require",
        sysfs_root: str | None = None,
    ) -> None:
        if low_latency not in LOW_LATENCY_CHOICES:
            raise ValueError(f"low_latency={low_latency!r}: expected one of "
                             f"{', '.join(LOW_LATENCY_CHOICES)}")
        if read_timeout_s < 0 or write_timeout_s < 0:
            raise ValueError(
                f"read_timeout_s={read_timeout_s}, write_timeout_s={write_timeout_s} must be >= 0"
            )
        super().__init__(32, now_ns, rig_watchdog_s)
        self.port = port
        self.baudrate = int(baudrate)
        self.read_timeout_s = float(read_timeout_s)
        self.write_timeout_s = float(write_timeout_s)
        self._ser: Any = None
        self._fd: int | None = None
        self._excl = False
        self._dec = StreamDecoder()
        self._bytes_rx = 0
        self._cfg_seq = 0
        self.low_latency = low_latency
        self.sysfs_root = sysfs_root
        #: What :func:`probe_port` found at the last open (``None``: not probed).
        self.port_info: PortInfo | None = None

    def __repr__(self) -> str:
        return f"SerialRig({self.port!r}, baudrate={self.baudrate})"

    # ------------------------------------------------------------------ life cycle
    def open(self) -> None:
        """Open and configure the port (raw mode, timeouts), flush stale input."""
        if self._ser is not None:
            return
        try:
            ser = serial.serial_for_url(
                self.port, baudrate=self.baudrate, timeout=self.read_timeout_s,
                write_timeout=self.write_timeout_s, exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as e:
            if getattr(e, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
                raise HalOpenError(
                    f"serial: {self.port!r} is in use by another process (exclusive lock"
                    f" held; is another maglev-rt daemon running on this rig?): {e}") from e
            raise HalOpenError(f"serial: cannot open {self.port!r}: {e}") from e
        # pyserial's posix open() already puts the tty in raw mode (no echo, no line
        # editing, no CR/LF mapping); tests check it on a pty.
        # A local tty (serialposix): read its non-blocking descriptor directly, one
        # syscall per drain. URL handlers (loop://, socket://, rfc2217://) go through
        # pyserial, which may decode a protocol on top of the descriptor.
        self._fd = None
        self._excl = False
        if isinstance(ser, serial.Serial) and hasattr(ser, "fd"):
            try:
                fd = ser.fileno()
                os.set_blocking(fd, False)
                self._fd = fd
            except (serial.SerialException, OSError, ValueError):
                self._fd = None
            if self._fd is not None:
                with contextlib.suppress(OSError):
                    fcntl.ioctl(self._fd, termios.TIOCEXCL)
                    self._excl = True
        if self.low_latency != "ignore" and self._fd is not None:
            try:
                info = probe_port(self.port, self._fd, self.sysfs_root)
            except (OSError, ValueError) as e:
                info = PortInfo(text=f"serial: {self.port}: probe failed: {e}")
            self.port_info = info
            _log.info(info.text)
            if info.problem and self.low_latency == "require":
                self._fd = None
                ser.close()
                raise HalOpenError(info.problem + ' (or [hal.serial] low_latency = "warn")')
            if info.problem:
                _log.warning(info.problem)
        try:
            ser.reset_input_buffer()
        except (serial.SerialException, OSError) as e:
            ser.close()
            raise HalOpenError(f"serial: cannot flush {self.port!r}: {e}") from e
        self._ser = ser
        self._dec.resync()
        self._dec.other_version = None
        self._link_opened()

    def close(self) -> None:
        """Send a disarm COMMAND (best effort) and close the port. Idempotent."""
        ser = self._ser
        if ser is None:
            return
        fd, self._fd = self._fd, None
        self._ser = None
        with contextlib.suppress(Exception):
            self._cmd_seq += 1
            ser.write(encode_command(self._cmd_seq, SAFE_U_V, 0, 0))  # names no sample
        if fd is not None and self._excl:
            with contextlib.suppress(OSError):
                fcntl.ioctl(fd, termios.TIOCNXCL)
            self._excl = False
        with contextlib.suppress(Exception):
            ser.close()

    @property
    def serial_port(self) -> Any:
        """The underlying pyserial object (``None`` when closed); tests and diagnostics."""
        return self._ser

    # ------------------------------------------------------------------ real time
    def _consume(self, data: bytes) -> None:
        self._bytes_rx += len(data)
        for m in self._dec.feed(data):
            self._take(m)

    def _drain(self, ser: Any) -> None:
        """Read everything queued now (a hang-up of the peer raises)."""
        fd = self._fd
        if fd is None:
            n = ser.in_waiting
            if n:
                self._consume(ser.read(n))
            return
        empty_but_ready = False
        while True:
            try:
                data = os.read(fd, _READ_CHUNK)
            except BlockingIOError:
                return
            if data:
                self._consume(data)
                if len(data) < _READ_CHUNK:
                    return
                continue
            # pyserial sets VMIN = 0: an empty read means no data, unless the device also
            # reports readiness, twice (a disconnected device; a pty hang-up raises EIO).
            # Once could be a frame arriving between the read and the select.
            if empty_but_ready:
                raise serial.SerialException(
                    "device reports readiness to read but returned no data (disconnected?)"
                )
            ready, _, _ = select.select([fd], [], [], 0.0)
            if not ready:
                return
            empty_but_ready = True

    def _wait(self, ser: Any) -> None:
        """Wait up to ``read_timeout_s`` for a new sample."""
        deadline = time.monotonic() + self.read_timeout_s
        while not self._fresh:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            if self._fd is not None:
                ready, _, _ = select.select([self._fd], [], [], remaining)
                if not ready:
                    return
            else:
                data = ser.read(1)  # blocks up to the port timeout (= read_timeout_s)
                if not data:
                    return
                self._consume(data)
            self._drain(ser)

    def _receive(self) -> None:
        """:meth:`RigLink.read`'s transport: drain the port, wait for a sample if asked."""
        self._rx(None)

    def _wait_rx(self, timeout_s: float) -> None:
        """:meth:`RigLink.wait_sample`'s transport: wait for bytes, then drain."""
        self._rx(timeout_s)

    def _rx(self, timeout_s: float | None) -> None:
        """Drain the port after waiting up to ``timeout_s`` for bytes (``None``: drain,
        then wait up to ``read_timeout_s`` for a sample)."""
        ser = self._ser
        if ser is None:
            raise HalReadError(f"serial: read on {self.port!r} before open()")
        try:
            if timeout_s is None:
                self._drain(ser)
                if not self._fresh and self.read_timeout_s > 0.0:
                    self._wait(ser)
                return
            if self._fd is not None:
                if timeout_s > 0.0:
                    select.select([self._fd], [], [], timeout_s)
            elif timeout_s > 0.0 and not ser.in_waiting:
                data = ser.read(1)  # up to the port timeout
                if data:
                    self._consume(data)
            self._drain(ser)
        except (serial.SerialException, OSError, ValueError) as e:
            raise self._lost(f"read from {self.port!r} failed: {e}") from e

    def _other_version(self) -> int | None:
        return self._dec.other_version

    def _send(self, u_v: float, flags: int, sample_seq: int) -> None:
        """:meth:`RigLink.write`'s transport: one COMMAND frame."""
        self._cmd_seq += 1
        try:
            frame = encode_command(self._cmd_seq, u_v, flags, sample_seq)
        except ValueError as e:
            raise HalWriteError(f"serial: cannot encode u_v={u_v!r} for {self.port!r}: {e}") from e
        self._write(frame)

    def _send_config(self, watchdog_ms: int) -> None:
        """One CONFIG frame (the rig's watchdog time); preceded by a 0x00 that ends any
        partial frame left on the line."""
        self._cfg_seq += 1
        self._write(b"\x00" + encode_config(self._cfg_seq, watchdog_ms))

    def _write(self, frame: bytes) -> None:
        """Send ``frame``: one non-blocking ``os.write`` on a local tty, else pyserial's."""
        ser = self._ser
        if ser is None:
            raise HalWriteError(f"serial: write on {self.port!r} before open()")
        if self._fd is not None:
            self._write_fd(self._fd, frame)
            return
        try:
            ser.write(frame)
        except serial.SerialTimeoutException as e:
            raise HalWriteError(
                f"serial: write to {self.port!r} timed out after {self.write_timeout_s} s"
            ) from e
        except (serial.SerialException, OSError) as e:
            raise self._lost(f"write to {self.port!r} failed: {e}") from e

    def _write_fd(self, fd: int, frame: bytes) -> None:
        """Write ``frame`` to the tty, waiting at most ``write_timeout_s`` for room.

        pyserial's own ``write`` is avoided here: after a complete write it still checks
        its timer and selects, so a write that was merely preempted past the timeout
        raises ``SerialTimeoutException`` although every byte went out.
        """
        try:
            if os.write(fd, frame) == len(frame):  # the usual case: no select, no copy
                return
        except BlockingIOError:
            pass
        except OSError as e:
            raise self._lost(f"write to {self.port!r} failed: {e}") from e
        view = memoryview(frame)
        deadline = time.monotonic() + self.write_timeout_s
        while True:
            try:
                n = os.write(fd, view)
            except BlockingIOError:
                n = 0
            except OSError as e:
                raise self._lost(f"write to {self.port!r} failed: {e}") from e
            if n == len(view):
                return
            view = view[n:]
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise HalWriteError(f"serial: write to {self.port!r} timed out after "
                                    f"{self.write_timeout_s} s ({len(view)} bytes left)")
            select.select([], [fd], [], remaining)

    # ------------------------------------------------------------------ extras
    @property
    def rig_t_us(self) -> int:
        """The rig's clock (us, u32) in the newest sample."""
        return self._rig_t_us

    def counters(self) -> dict[str, int]:
        """Decoder counters (``frames_ok``, ``rejected_<reason>``) plus samples, stale
        reads, lost/duplicate samples, status frames, unexpected messages, commands
        sent and bytes received; after a probe, ``latency_timer_ms`` and
        ``async_low_latency`` (-1: none / not a UART)."""
        out = self._add_rx_counters(self._dec.counters())
        out.update(
            status_frames=self._n_status, unexpected_messages=self._n_unexpected,
            commands_sent=self._n_commands, bytes_rx=self._bytes_rx,
        )
        info = self.port_info
        if info is not None:  # -1: none (no latency timer; not a UART)
            out.update(latency_timer_ms=-1 if info.latency_timer_ms is None
                       else info.latency_timer_ms,
                       async_low_latency=-1 if info.low_latency is None
                       else int(info.low_latency))
        return out
