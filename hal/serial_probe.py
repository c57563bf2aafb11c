"""What is behind a serial port, and its low-latency options set where permitted.

:func:`probe_port` (called by :class:`hal.serial.SerialRig` at open) reads the tty's
driver from sysfs (``ftdi_sio``, ``cdc_acm``, ...; none for a pty), a usb-serial adapter's
``latency_timer`` (an FTDI holds received bytes up to it, 16 ms by default, and Linux's
512-byte read URB then waits for the timer's short packet: the loop sees samples in bursts
16 to 62 ms apart and faults on stale data, ``tests/test_usb_link.py``), writes 1 there
when it may, and sets ``ASYNC_LOW_LATENCY`` (``TIOCGSERIAL``/``TIOCSSERIAL``) where the
driver permits it (a pty answers ENOTTY: not a UART). The sysfs root is
:data:`SYSFS_ROOT` or a parameter (tests point it at a fake tree).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import errno
import fcntl
import os
import termios
from pathlib import Path

#: Where sysfs is mounted (tests point :func:`probe_port` at a fake tree).
SYSFS_ROOT = "/sys"
#: ``low_latency`` policies: refuse to open, warn, or do not look.
LOW_LATENCY_CHOICES = ("require", "warn", "ignore")
#: The udev rule that sets the latency timer at plug-in (install: firmware/PORTING.md).
UDEV_RULE = "docs/99-maglev-rt-serial.rules"
ASYNC_LOW_LATENCY = 1 << 13  # linux/tty_flags.h


class _SerialStruct(ctypes.Structure):
    """``struct serial_struct`` of ``linux/serial.h`` (``TIOCGSERIAL``)."""

    _fields_ = [("type", ctypes.c_int), ("line", ctypes.c_int), ("port", ctypes.c_uint),
                ("irq", ctypes.c_int), ("flags", ctypes.c_int),
                ("xmit_fifo_size", ctypes.c_int), ("custom_divisor", ctypes.c_int),
                ("baud_base", ctypes.c_int), ("close_delay", ctypes.c_ushort),
                ("io_type", ctypes.c_char), ("reserved_char", ctypes.c_char),
                ("hub6", ctypes.c_int), ("closing_wait", ctypes.c_ushort),
                ("closing_wait2", ctypes.c_ushort), ("iomem_base", ctypes.c_void_p),
                ("iomem_reg_shift", ctypes.c_ushort), ("port_high", ctypes.c_uint),
                ("iomap_base", ctypes.c_ulong)]


@dataclasses.dataclass
class PortInfo:
    """What :func:`probe_port` found behind a serial port.

    ``driver``: the tty's kernel driver (``None``: not in sysfs, e.g. a pty);
    ``latency_timer_ms``: a usb-serial adapter's latency timer after the probe (``None``:
    none, e.g. ``cdc_acm``); ``low_latency``: ``ASYNC_LOW_LATENCY`` after the probe
    (``None``: not a UART, ``TIOCGSERIAL`` answered ENOTTY/EINVAL); ``problem``: why the link
    delays samples, with the fix (``""``: none); ``text``: one line for a log.
    """

    driver: str | None = None
    latency_timer_ms: int | None = None
    low_latency: bool | None = None
    problem: str = ""
    text: str = ""


def _low_latency_flag(fd: int) -> bool | None:
    """Set ``ASYNC_LOW_LATENCY`` if the driver lets us; its state after (``None``: not a
    UART)."""
    ss = _SerialStruct()
    try:
        fcntl.ioctl(fd, termios.TIOCGSERIAL, ss)
    except OSError as e:
        if e.errno in (errno.ENOTTY, errno.EINVAL):
            return None
        raise
    if not ss.flags & ASYNC_LOW_LATENCY:
        ss.flags |= ASYNC_LOW_LATENCY
        with contextlib.suppress(OSError):  # EPERM, or a driver that refuses the flags
            fcntl.ioctl(fd, termios.TIOCSSERIAL, ss)
        with contextlib.suppress(OSError):
            fcntl.ioctl(fd, termios.TIOCGSERIAL, ss)
    return bool(ss.flags & ASYNC_LOW_LATENCY)


def probe_port(port: str, fd: int | None, sysfs_root: str | None = None) -> PortInfo:
    """Find out what is behind ``port`` and set its low-latency options where permitted.

    Parameters
    ----------
    port : the device path as configured (symlinks such as ``/dev/serial/by-id/...``
        are resolved to the tty's name).
    fd : its open descriptor for ``TIOCGSERIAL`` (``None``: skip the ioctl).
    sysfs_root : where sysfs is (default :data:`SYSFS_ROOT`).

    The latency timer (``<sysfs>/class/tty/<name>/device/latency_timer``, the same file
    as ``/sys/bus/usb-serial/devices/<name>/latency_timer``) is written 1 when above 1 ms;
    one left above 1 ms is :attr:`PortInfo.problem`, naming the command that fixes it.
    """
    root = Path(SYSFS_ROOT if sysfs_root is None else sysfs_root)
    name = os.path.basename(os.path.realpath(port))
    info = PortInfo()
    dev = root / "class" / "tty" / name / "device"
    if dev.exists():
        drv = dev / "driver"
        info.driver = os.path.basename(os.path.realpath(drv)) if drv.exists() else None
        timer = dev / "latency_timer"
        if timer.exists():
            ms = int(timer.read_text().strip() or 0)
            if ms > 1:
                try:
                    timer.write_text("1")
                    ms = int(timer.read_text().strip() or 0)
                except OSError as e:
                    why = e.strerror or str(e)
                    info.problem = (
                        f"serial: {port} ({info.driver or 'usb-serial'}) has a {ms} ms latency"
                        f" timer, not writable here ({why}): received bytes wait up to {ms} ms,"
                        f" the loop gets its samples in bursts and faults on stale data. Fix:"
                        f" `echo 1 | sudo tee /sys/bus/usb-serial/devices/{name}/latency_timer`"
                        f" (until unplugged), or install {UDEV_RULE} (firmware/PORTING.md,"
                        f" \"USB serial adapters\")")
            if not info.problem and ms > 1:
                info.problem = (f"serial: {port}: latency timer still {ms} ms after writing 1;"
                                f" install {UDEV_RULE} (firmware/PORTING.md)")
            info.latency_timer_ms = ms
    if fd is not None:
        info.low_latency = _low_latency_flag(fd)
    parts = [f"driver {info.driver}" if info.driver else "no sysfs tty (a pty?)"]
    if info.latency_timer_ms is not None:
        parts.append(f"latency timer {info.latency_timer_ms} ms")
    elif info.driver == "cdc_acm":
        parts.append("USB CDC: no latency timer; bulk data on 1 ms USB full-speed frames")
    parts.append("not a UART (no TIOCGSERIAL)" if info.low_latency is None
                 else f"ASYNC_LOW_LATENCY {'on' if info.low_latency else 'off'}")
    info.text = f"serial: {port}: " + ", ".join(parts)
    return info
