"""DAQ-card backend: the Feedback rig on a comedi card (Advantech PCI-1711, ``adv_pci1710``).

libcomedi is bound through :mod:`ctypes` (Debian package ``libcomedi0``), so the backend
needs no compiled module and no Python binding matching the interpreter. Conversions are
comedilib's linear map computed here, with an explicit, counted output clamp and an ADC
rail read as ``STATUS_INVALID`` (``docs/daq-wiring.md``, "Ranges" and "Offset and clamp"); as
``comedi_to_phys`` is never called, its process-global out-of-range setting is left alone.

Real-time path: ``read()`` and ``write()`` make one ctypes call each into a preallocated
``c_uint`` (its ``byref`` is built once at ``open()``), and touch no Python containers;
``write()`` also toggles the heartbeat line (one ``comedi_dio_write`` when due) and stores
its count in the dead-man's shared page (:mod:`hal.daq_deadman`; no system call).

One piece (over 450 lines): the ctypes binding of comedilib, the range conversions and
the device are one backend and are only used together.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import math
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hal.base import (
    STATUS_INVALID,
    STATUS_OK,
    Device,
    HalDependencyError,
    HalOpenError,
    HalReadError,
    HalWriteError,
    NowNs,
    Sample,
)
from hal.daq_deadman import Beat, DeadMan
from hal.daq_deadman import start as start_deadman
from hal.lock import lock_fd
from hal.protocol import SAFE_U_V

#: Debian package providing the C library.
DEBIAN_PACKAGE = "libcomedi0"
#: Kernel driver of the Advantech PCI-1711 in comedi.
KERNEL_DRIVER = "adv_pci1710"
#: Soname tried when :func:`ctypes.util.find_library` finds nothing.
FALLBACK_SONAME = "libcomedi.so.0"

#: Analog reference names (config ``aref``) -> comedi ``AREF_*`` values (comedi.h).
AREF_BY_NAME = {"ground": 0, "common": 1, "diff": 2, "other": 3}
#: Subdevice flag telling that a reference is supported, per ``AREF_*`` (``SDF_GROUND``...).
_SDF_FOR_AREF = {0: 0x0010_0000, 1: 0x0020_0000, 2: 0x0040_0000, 3: 0x0080_0000}
_AREF_GROUND = 0
_UNIT_VOLT = 0
_UNIT_NAMES = {0: "V", 1: "mA", 2: "(no unit)"}
_SUBD_AI = 1
_SUBD_AO = 2
_SUBD_DO = 4
_SUBD_DIO = 5
_COMEDI_OUTPUT = 1
_SUBD_NAMES = {0: "unused", 1: "analog input", 2: "analog output", 3: "digital input",
               4: "digital output", 5: "digital I/O", 6: "counter", 7: "timer", 8: "memory",
               9: "calibration", 10: "processor"}
#: Tolerance when checking that the output limits lie inside the output range (V).
_RANGE_TOL_V = 1e-9


class ComediRange(ctypes.Structure):
    """``comedi_range`` of comedilib.h: ``{double min; double max; unsigned int unit;}``."""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


# --------------------------------------------------------------------------- conversions


class LinearConversion:
    """Raw code <-> volts for one channel range, comedilib's linear map, no silent clipping.

    Parameters
    ----------
    min_v, max_v : float
        Physical span of the range in V (``comedi_range.min``/``.max``).
    maxdata : int
        Largest code of the converter (``comedi_get_maxdata``; 4095 for 12 bits).

    Notes
    -----
    Code 0 is ``min_v`` and code ``maxdata`` is ``max_v`` (as ``comedi_to_phys``); ``to_raw``
    rounds half up (as ``comedi_from_phys``) and limits to ``[0, maxdata]``: callers that
    must know about clipping clamp the voltage first (see :class:`OutputMap`).
    """

    __slots__ = ("max_v", "maxdata", "min_v", "span_v", "v_per_count")

    def __init__(self, min_v: float, max_v: float, maxdata: int) -> None:
        if not (math.isfinite(min_v) and math.isfinite(max_v) and max_v > min_v):
            raise ValueError(f"range must satisfy min < max, got [{min_v}, {max_v}] V")
        if int(maxdata) < 1:
            raise ValueError(f"maxdata must be >= 1, got {maxdata}")
        self.min_v = float(min_v)
        self.max_v = float(max_v)
        self.maxdata = int(maxdata)
        self.span_v = self.max_v - self.min_v
        self.v_per_count = self.span_v / self.maxdata

    def to_volts(self, raw: int) -> float:
        """Volts for code ``raw`` (not limited: a code above ``maxdata`` extrapolates)."""
        return raw / self.maxdata * self.span_v + self.min_v  # comedi_to_phys's arithmetic

    def to_raw(self, volts: float) -> int:
        """Nearest code for ``volts``, limited to ``[0, maxdata]``."""
        # Same arithmetic as comedi_from_phys, so both give the same code for every input.
        s = (volts - self.min_v) / self.span_v * self.maxdata + 0.5
        if s <= 0.0:
            return 0
        if s >= self.maxdata:
            return self.maxdata
        return int(s)


class OutputMap:
    """Control voltage -> output code: scale, add the offset, clamp explicitly, convert.

    Parameters
    ----------
    conversion : LinearConversion
        The output channel's range.
    offset_v : float
        Added to the scaled control voltage (one published model of the rig: +5 V).
    min_v, max_v : float
        Clamp for the card's output voltage (after the offset), inside the range.

    Attributes
    ----------
    gain : float
        Card volts per control volt (its sign: the wiring's; ``docs/daq-wiring.md``,
        "Calibration").

    Attributes
    ----------
    clamp_count : int
        Number of commands whose output voltage fell outside ``[min_v, max_v]``.
    """

    __slots__ = ("clamp_count", "conversion", "gain", "max_v", "min_v", "offset_v")

    def __init__(self, conversion: LinearConversion, *, offset_v: float, min_v: float,
                 max_v: float, gain: float = 1.0) -> None:
        if not (math.isfinite(offset_v) and math.isfinite(min_v) and math.isfinite(max_v)
                and math.isfinite(gain) and gain != 0):
            raise ValueError("offset and limits must be finite, the gain finite and non-zero")
        if not min_v < max_v:
            raise ValueError(f"output limits must satisfy min < max, got [{min_v}, {max_v}] V")
        if min_v < conversion.min_v - _RANGE_TOL_V or max_v > conversion.max_v + _RANGE_TOL_V:
            raise ValueError(f"output limits [{min_v:g}, {max_v:g}] V are outside the output "
                             f"range [{conversion.min_v:g}, {conversion.max_v:g}] V")
        self.conversion = conversion
        self.gain = float(gain)
        self.offset_v = float(offset_v)
        self.min_v = float(min_v)
        self.max_v = float(max_v)
        self.clamp_count = 0

    def output_v(self, u_v: float) -> float:
        """Card output voltage for control voltage ``u_v``: ``gain * u_v + offset_v``, then
        the clamp (counted).

        Raises
        ------
        ValueError
            If ``u_v`` is NaN (there is no meaningful voltage to clamp it to).
        """
        v = self.gain * u_v + self.offset_v
        if v < self.min_v:
            self.clamp_count += 1
            return self.min_v
        if v > self.max_v:
            self.clamp_count += 1
            return self.max_v
        if v != v:  # NaN fails both comparisons above
            raise ValueError("control voltage is NaN")
        return v

    def to_raw(self, u_v: float) -> int:
        """Output code for control voltage ``u_v`` (see :meth:`output_v`)."""
        return self.conversion.to_raw(self.output_v(u_v))


# --------------------------------------------------------------------------- libcomedi


class _Comedi:
    """libcomedi functions with their C signatures (comedilib.h), bound once."""

    def __init__(self, lib: ctypes.CDLL) -> None:
        c_uint, c_int, c_void_p = ctypes.c_uint, ctypes.c_int, ctypes.c_void_p
        sig: dict[str, tuple[Any, list[Any]]] = {
            "comedi_open": (c_void_p, [ctypes.c_char_p]),
            "comedi_close": (c_int, [c_void_p]),
            "comedi_fileno": (c_int, [c_void_p]),
            "comedi_errno": (c_int, []),
            "comedi_strerror": (ctypes.c_char_p, [c_int]),
            "comedi_get_n_subdevices": (c_int, [c_void_p]),
            "comedi_get_subdevice_type": (c_int, [c_void_p, c_uint]),
            "comedi_get_subdevice_flags": (c_int, [c_void_p, c_uint]),
            "comedi_get_n_channels": (c_int, [c_void_p, c_uint]),
            "comedi_get_n_ranges": (c_int, [c_void_p, c_uint, c_uint]),
            "comedi_get_range": (ctypes.POINTER(ComediRange), [c_void_p, c_uint, c_uint, c_uint]),
            "comedi_get_maxdata": (c_uint, [c_void_p, c_uint, c_uint]),
            "comedi_get_driver_name": (ctypes.c_char_p, [c_void_p]),
            "comedi_get_board_name": (ctypes.c_char_p, [c_void_p]),
            "comedi_data_read": (c_int, [c_void_p, c_uint, c_uint, c_uint, c_uint,
                                         ctypes.POINTER(c_uint)]),
            "comedi_data_write": (c_int, [c_void_p, c_uint, c_uint, c_uint, c_uint, c_uint]),
            "comedi_dio_config": (c_int, [c_void_p, c_uint, c_uint, c_uint]),
            "comedi_dio_write": (c_int, [c_void_p, c_uint, c_uint, c_uint]),
        }
        for name, (restype, argtypes) in sig.items():
            fn = getattr(lib, name)  # AttributeError if the symbol is missing
            fn.restype = restype
            fn.argtypes = argtypes
            setattr(self, name.removeprefix("comedi_"), fn)

    if TYPE_CHECKING:  # the functions above, set in __init__ under their short names
        def __getattr__(self, name: str) -> Callable[..., Any]: ...


def _bind_comedi(library: str | None) -> _Comedi:
    """Load and bind libcomedi. ``library`` is a name or path; None searches the system.

    Raises
    ------
    HalDependencyError
        If the library cannot be loaded or lacks the comedilib functions.
    """
    names = [library] if library else [ctypes.util.find_library("comedi"), FALLBACK_SONAME]
    install = f"install the Debian package {DEBIAN_PACKAGE} (apt-get install {DEBIAN_PACKAGE})"
    tried: list[str] = []
    for name in names:
        if not name or name in tried:
            continue
        tried.append(name)
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        try:
            return _Comedi(lib)
        except AttributeError as exc:
            raise HalDependencyError(f"DAQ backend: {name} does not look like comedilib ({exc}); "
                                     f"{install}") from exc
    raise HalDependencyError(f"DAQ backend needs the comedi C library (tried {', '.join(tried)}): "
                             f"{install}")


def _comedi_error(cls: type[OSError], c: _Comedi, what: str,
                  hint: Callable[[int], str] | None = None) -> OSError:
    """``cls("<what>: <comedi's error string>[; <hint(code)>]")`` for comedi's last error,
    its ``errno`` set when the code is a system errno (not a comedilib code)."""
    err = int(c.errno())
    msg = c.strerror(err)
    text = f"{what}: {msg.decode(errors='replace') if msg else f'comedi error {err}'}"
    exc = cls(text + (f"; {hint(err)}" if hint else ""))
    if err in errno.errorcode:
        exc.errno = err
    return exc


def _driver_hint(device: str, err: int) -> str:
    """What to do when ``comedi_open(device)`` failed with ``err`` (errno or comedi code)."""
    if err == errno.EACCES:
        first = (f"no permission on {device}: add the user to the 'iocard' group (udev rule of "
                 f"{DEBIAN_PACKAGE}) and log in again, or run as root")
    elif err == errno.ENOTTY:
        first = f"{device} is not a comedi device node (expected /dev/comediN)"
    elif os.path.isdir(f"/sys/module/{KERNEL_DRIVER}"):
        first = f"the kernel driver {KERNEL_DRIVER} is loaded but no card is attached to it"
    else:
        first = f"the kernel driver {KERNEL_DRIVER} is not loaded"
    return (f"{first}. The Advantech PCI-1711 card needs the comedi kernel driver "
            f"{KERNEL_DRIVER}: `sudo modprobe {KERNEL_DRIVER}` attaches the card as "
            f"/dev/comedi0 (old kernels without PCI auto-attach need "
            f"`sudo comedi_config /dev/comedi0 {KERNEL_DRIVER}`); check it with "
            f"`comedi_board_info /dev/comedi0` (docs/daq-wiring.md)")


# --------------------------------------------------------------------------- the device


class DaqRig(Device):
    """The rig through a comedi DAQ card: sensor on an analog input, coil on an output.

    Keyword parameters are the ``[hal.daq]`` config keys (plus ``now_ns`` and ``library``).

    Parameters
    ----------
    device : str
        Comedi device node.
    ai_subdevice, ai_channel, ai_range : int
        Sensor input: subdevice, channel and range index (the PCI-1711's:
        ``docs/daq-wiring.md``, "Channels" and "Ranges").
    aref : str
        Input reference: ``"ground"``, ``"common"``, ``"diff"`` or ``"other"`` (checked
        against the subdevice's flags at open).
    ai_gain, ai_offset_v : float
        ``y_v = ai_gain * (card input, V) + ai_offset_v`` (a negative gain: an inverting
        stage; ``docs/daq-wiring.md``, "Calibration").
    ao_subdevice, ao_channel, ao_range : int
        Coil output: subdevice, channel and range index.
    ao_gain, ao_offset_v : float
        Card output ``= ao_gain * u_v + ao_offset_v`` before the clamp (published model:
        gain 1, +5 V).
    ao_min_v, ao_max_v : float
        Clamp of the card's output voltage; must lie inside the output range.
    heartbeat_subdevice, heartbeat_channel : int
        Digital output toggled by :meth:`write` for the hardware monostable (channel -1:
        no heartbeat line).
    heartbeat_hz : float
        The heartbeat's square-wave frequency: a write toggles the line when half its
        period has passed since the previous toggle was due (at most one toggle a write).
    deadman_s : float
        No write for this long (after the first) or the daemon's death: the dead-man
        process (:mod:`hal.daq_deadman`) drives the output to ``safe_u_v``; 0: none.
    safe_u_v : float
        The control voltage the dead-man writes (the config's ``safety.safe_u_v``).
    now_ns : callable
        Clock for ``Sample.t_ns`` (monotonic ns).
    library : str or None
        Name or path of libcomedi; None searches the system (``libcomedi.so.0``).
    """

    name = "daq"

    def __init__(self, *, device: str, ai_subdevice: int, ai_channel: int, ai_range: int,
                 aref: str, ao_subdevice: int, ao_channel: int, ao_range: int,
                 ao_offset_v: float, ao_min_v: float, ao_max_v: float,
                 ai_gain: float = 1.0, ai_offset_v: float = 0.0, ao_gain: float = 1.0,
                 heartbeat_subdevice: int = 3, heartbeat_channel: int = -1,
                 heartbeat_hz: float = 100.0, deadman_s: float = 0.0,
                 safe_u_v: float = SAFE_U_V,
                 now_ns: NowNs = time.monotonic_ns, library: str | None = None) -> None:
        if aref not in AREF_BY_NAME:
            raise ValueError(f"aref must be one of {sorted(AREF_BY_NAME)}, got {aref!r}")
        for key, val in (("ai_subdevice", ai_subdevice), ("ai_channel", ai_channel),
                         ("ai_range", ai_range), ("ao_subdevice", ao_subdevice),
                         ("ao_channel", ao_channel), ("ao_range", ao_range)):
            if int(val) != val or val < 0:
                raise ValueError(f"{key} must be a non-negative integer, got {val!r}")
        if not (math.isfinite(ao_offset_v) and ao_min_v < ao_max_v):
            raise ValueError(f"need a finite ao_offset_v and ao_min_v < ao_max_v, got "
                             f"{ao_offset_v}, [{ao_min_v}, {ao_max_v}] V")
        for name, gain in (("ai_gain", ai_gain), ("ao_gain", ao_gain)):
            if not (math.isfinite(gain) and gain != 0):
                raise ValueError(f"{name} must be finite and non-zero, got {gain!r}")
        if not (math.isfinite(ai_offset_v) and math.isfinite(safe_u_v) and heartbeat_hz > 0
                and deadman_s >= 0 and heartbeat_channel >= -1):
            raise ValueError(f"need a finite ai_offset_v and safe_u_v, heartbeat_hz > 0, "
                             f"deadman_s >= 0 and heartbeat_channel >= -1, got {ai_offset_v},"
                             f" {safe_u_v}, {heartbeat_hz}, {deadman_s}, {heartbeat_channel}")
        self.device = device
        self.ai_subdevice, self.ai_channel, self.ai_range = ai_subdevice, ai_channel, ai_range
        self.aref = aref
        self.ao_subdevice, self.ao_channel, self.ao_range = ao_subdevice, ao_channel, ao_range
        self.ao_offset_v, self.ao_min_v, self.ao_max_v = ao_offset_v, ao_min_v, ao_max_v
        self.ai_gain, self.ai_offset_v, self.ao_gain = ai_gain, ai_offset_v, ao_gain
        self.heartbeat_subdevice, self.heartbeat_channel = heartbeat_subdevice, heartbeat_channel
        self.heartbeat_hz, self.deadman_s, self.safe_u_v = heartbeat_hz, deadman_s, safe_u_v
        self._hb_half_ns = round(0.5e9 / heartbeat_hz)
        self._hb_due_ns = 0
        self._hb_level = 0
        self._t_read_ns = 0
        self.heartbeat_toggles = 0
        self._deadman: DeadMan | None = None
        self._beat: Beat | None = None
        self._now_ns = now_ns
        self._library = library
        self._aref_code = AREF_BY_NAME[aref]

        self._c: _Comedi | None = None
        self._dev: ctypes.c_void_p | None = None
        self._raw = ctypes.c_uint(0)
        self._raw_ref = ctypes.byref(self._raw)
        self.ai_conversion: LinearConversion | None = None
        self.ao_map: OutputMap | None = None
        self.board_name = ""
        self.driver_name = ""
        self._seq = -1
        self._ai_reads = 0
        self._ai_rail = 0
        self._ao_writes = 0
        self._read_errors = 0
        self._write_errors = 0
        self.last_raw_in = 0
        self.last_raw_out = -1

    # -- life cycle (outside real time) -------------------------------------------------

    def open(self) -> None:
        """Load libcomedi, open the device, check the channels, precompute the maps.

        Raises
        ------
        HalDependencyError
            libcomedi is not installed (names the Debian package ``libcomedi0``).
        HalOpenError
            The device node is missing or not usable, or the configured subdevices,
            channels, ranges, reference or output limits do not fit the card.
        """
        if self._dev is not None:
            return
        c = _bind_comedi(self._library)
        handle = c.open(self.device.encode())
        if not handle:
            raise _comedi_error(HalOpenError, c, f"cannot open DAQ device {self.device}",
                                lambda err: _driver_hint(self.device, err))
        dev = ctypes.c_void_p(handle)
        try:
            # a second daemon on the same card fails here, before it writes anything
            lock_fd(int(c.fileno(dev)), f"DAQ device {self.device}")
            ai_conv = self._check_channel(c, dev, "ai", self.ai_subdevice, self.ai_channel,
                                          self.ai_range, _SUBD_AI)
            flags = int(c.get_subdevice_flags(dev, self.ai_subdevice))
            if flags >= 0 and not flags & _SDF_FOR_AREF[self._aref_code]:
                ok = [n for n, code in AREF_BY_NAME.items() if flags & _SDF_FOR_AREF[code]]
                raise HalOpenError(
                    f"{self.device}: aref={self.aref!r} is not supported by analog input "
                    f"subdevice {self.ai_subdevice}; supported: {', '.join(ok) or 'none'}")
            ao_conv = self._check_channel(c, dev, "ao", self.ao_subdevice, self.ao_channel,
                                          self.ao_range, _SUBD_AO)
            try:
                ao_map = OutputMap(ao_conv, offset_v=self.ao_offset_v, min_v=self.ao_min_v,
                                   max_v=self.ao_max_v, gain=self.ao_gain)
            except ValueError as exc:
                raise HalOpenError(
                    f"{self.device}: ao_min_v/ao_max_v do not fit ao_range={self.ao_range}: "
                    f"{exc}; choose an ao_range that covers them (PCI-1711: 0 = 0-5 V, "
                    f"1 = 0-10 V) or narrow the limits") from exc
            self.driver_name = (c.get_driver_name(dev) or b"").decode(errors="replace")
            self.board_name = (c.get_board_name(dev) or b"").decode(errors="replace")
            if self.heartbeat_channel >= 0:
                self._open_heartbeat(c, dev)
            if self.deadman_s > 0:
                before = ao_map.clamp_count
                safe_raw = ao_map.to_raw(self.safe_u_v)
                ao_map.clamp_count = before
                try:
                    self._deadman = start_deadman(
                        device=self.device, library=self._library,
                        ao_subdevice=self.ao_subdevice, ao_channel=self.ao_channel,
                        ao_range=self.ao_range, safe_raw=safe_raw, safe_u_v=self.safe_u_v,
                        deadman_s=self.deadman_s)
                except (OSError, RuntimeError) as exc:
                    raise HalOpenError(
                        f"{self.device}: {exc} (deadman_s = 0 runs without it:"
                        " docs/daq-wiring.md, \"The software dead-man\")") from exc
                self._beat = self._deadman.beat
        except BaseException:
            c.close(dev)
            raise
        self._c, self._dev = c, dev
        self.ai_conversion, self.ao_map = ai_conv, ao_map

    def close(self) -> None:
        """Close the device (``comedi_close``). Safe to call twice and after a failed open.

        The output keeps its last value: driving the coil to its safe value before closing
        is the supervisor's job. The dead-man is told so and waited for.
        """
        dev, c = self._dev, self._c
        self._dev = None
        if self._deadman is not None:
            self._deadman.close()
            self._deadman = self._beat = None
        if dev is not None and c is not None:
            c.close(dev)

    # -- real-time path -----------------------------------------------------------------

    def read(self, out: Sample) -> None:
        """Read the sensor channel into ``out`` (``STATUS_INVALID`` at an ADC rail).

        Raises
        ------
        HalReadError
            The device is not open or ``comedi_data_read`` failed (comedi's error string).
        """
        dev, conv = self._dev, self.ai_conversion
        if dev is None or conv is None or self._c is None:
            raise HalReadError(f"DAQ device {self.device} is not open")
        t_ns = self._now_ns()
        ret = self._c.data_read(dev, self.ai_subdevice, self.ai_channel, self.ai_range,
                                self._aref_code, self._raw_ref)
        if ret < 0:
            self._read_errors += 1
            raise _comedi_error(HalReadError, self._c, f"comedi_data_read on {self.device} "
                                f"subdevice {self.ai_subdevice} channel {self.ai_channel} failed")
        raw = self._raw.value
        self.last_raw_in = raw
        self._seq += 1
        self._ai_reads += 1
        self._t_read_ns = t_ns
        # = ai_gain * conv.to_volts(raw) + ai_offset_v
        out.y_v = (raw / conv.maxdata * conv.span_v + conv.min_v) * self.ai_gain + self.ai_offset_v
        out.t_ns = out.rx_ns = t_ns
        out.seq = self._seq
        if raw <= 0 or raw >= conv.maxdata:
            self._ai_rail += 1
            out.status = STATUS_INVALID
        else:
            out.status = STATUS_OK

    def write(self, u_v: float) -> None:
        """Write control voltage ``u_v``: ``ao_gain * u_v + ao_offset_v``, clamped, to the
        output; toggle the heartbeat line when due (by the time of the last read).

        Raises
        ------
        HalWriteError
            The device is not open, the dead-man holds the output (nothing is written),
            ``u_v`` is NaN (nothing is written), or ``comedi_data_write`` or the heartbeat's
            ``comedi_dio_write`` failed (comedi's error string).
        """
        dev, amap, beat = self._dev, self.ao_map, self._beat
        if dev is None or amap is None or self._c is None:
            raise HalWriteError(f"DAQ device {self.device} is not open")
        if beat is not None and beat.tripped:
            self._write_errors += 1
            raise HalWriteError(f"{self.device}: the dead-man tripped (no write for more than"
                                f" deadman_s = {self.deadman_s} s: the daemon was stopped or"
                                f" hung) and holds the output at {self.safe_u_v} V")
        try:
            raw = amap.to_raw(u_v)
        except ValueError as exc:
            self._write_errors += 1
            raise HalWriteError(f"refusing to write u_v={u_v!r} to {self.device}") from exc
        ret = self._c.data_write(dev, self.ao_subdevice, self.ao_channel, self.ao_range,
                                 _AREF_GROUND, raw)
        if ret < 0:
            self._write_errors += 1
            raise _comedi_error(HalWriteError, self._c, f"comedi_data_write on {self.device} "
                                f"subdevice {self.ao_subdevice} channel {self.ao_channel} failed")
        self.last_raw_out = raw
        self._ao_writes += 1
        if beat is not None:
            beat.writes = self._ao_writes
            beat.last_ns = self._t_read_ns
        if self.heartbeat_channel >= 0 and self._t_read_ns >= self._hb_due_ns:
            self._hb_level ^= 1
            if self._c.dio_write(dev, self.heartbeat_subdevice, self.heartbeat_channel,
                                 self._hb_level) < 0:
                self._write_errors += 1
                raise _comedi_error(HalWriteError, self._c, f"heartbeat comedi_dio_write on "
                                    f"{self.device} subdevice {self.heartbeat_subdevice} "
                                    f"channel {self.heartbeat_channel} failed")
            self.heartbeat_toggles += 1
            # phase-locked to the half periods from the first toggle; after a stall, from now
            due = self._hb_due_ns + self._hb_half_ns
            if not self._hb_due_ns or due <= self._t_read_ns:
                due = self._t_read_ns + self._hb_half_ns
            self._hb_due_ns = due

    # -- off the loop -------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """Reads, saturated inputs, writes, clamped outputs, and failed calls."""
        return {"ai_reads": self._ai_reads, "ai_rail": self._ai_rail,
                "ao_writes": self._ao_writes, "heartbeat_toggles": self.heartbeat_toggles,
                "deadman_trips": self._beat.trips if self._beat is not None else 0,
                "ao_clamped": self.ao_map.clamp_count if self.ao_map is not None else 0,
                "read_errors": self._read_errors, "write_errors": self._write_errors}

    # -- helpers --------------------------------------------------------------------------

    def _open_heartbeat(self, c: _Comedi, dev: ctypes.c_void_p) -> None:
        """Check the heartbeat's digital line (a DIO line is set to output); drive it low."""
        sub, chan = self.heartbeat_subdevice, self.heartbeat_channel
        where = f"{self.device} (heartbeat_subdevice={sub})"
        n_sub = int(c.get_n_subdevices(dev))
        stype = int(c.get_subdevice_type(dev, sub)) if 0 <= sub < n_sub else -1
        if stype not in (_SUBD_DO, _SUBD_DIO):
            raise HalOpenError(f"{where}: subdevice is {_SUBD_NAMES.get(stype, 'absent')}, "
                               f"not digital output; see `comedi_board_info {self.device}`")
        n_chan = int(c.get_n_channels(dev, sub))
        if chan >= n_chan:
            raise HalOpenError(f"{where}: heartbeat_channel={chan}, the subdevice has {n_chan}")
        if (stype == _SUBD_DIO and c.dio_config(dev, sub, chan, _COMEDI_OUTPUT) < 0) or \
                c.dio_write(dev, sub, chan, 0) < 0:
            raise _comedi_error(HalOpenError, c, f"{where}: cannot drive the heartbeat line")
        self._hb_level, self._hb_due_ns = 0, 0

    def _check_channel(self, c: _Comedi, dev: ctypes.c_void_p, key: str, subdevice: int,
                       channel: int, range_index: int, want_type: int) -> LinearConversion:
        """Check one configured channel against the card; return its conversion."""
        where = f"{self.device} ({key}_subdevice={subdevice})"
        n_sub = int(c.get_n_subdevices(dev))
        if not 0 <= subdevice < n_sub:
            raise HalOpenError(f"{where}: the card has {n_sub} subdevices (0..{n_sub - 1})")
        stype = int(c.get_subdevice_type(dev, subdevice))
        if stype != want_type:
            raise HalOpenError(f"{where}: subdevice is {_SUBD_NAMES.get(stype, stype)}, not "
                               f"{_SUBD_NAMES[want_type]}; see `comedi_board_info {self.device}`")
        n_chan = int(c.get_n_channels(dev, subdevice))
        if not 0 <= channel < n_chan:
            raise HalOpenError(f"{where}: {key}_channel={channel}, the subdevice has {n_chan}")
        n_rng = int(c.get_n_ranges(dev, subdevice, channel))
        rng_p = c.get_range(dev, subdevice, channel, range_index) if range_index < n_rng else None
        if not rng_p:
            raise HalOpenError(f"{where}: {key}_range={range_index}, the channel has {n_rng}")
        rng = rng_p.contents
        if rng.unit != _UNIT_VOLT:
            raise HalOpenError(f"{where}: {key}_range={range_index} is in "
                               f"{_UNIT_NAMES.get(rng.unit, rng.unit)}, not volts")
        maxdata = int(c.get_maxdata(dev, subdevice, channel))
        if maxdata < 1:
            raise HalOpenError(f"{where}: comedi_get_maxdata failed")
        return LinearConversion(rng.min, rng.max, maxdata)
