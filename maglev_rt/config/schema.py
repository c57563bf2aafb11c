"""What the configuration keys are: the schema as frozen dataclasses.

Each key is one line, ``name: type = key(default, doc, checks...)``: its type from the
annotation, its unit and meaning from ``doc`` (also its comment in ``config.toml``), its
single-value checks from a :class:`KeySpec`. A nested dataclass is a TOML table,
``tuple[X, ...]`` an array (of tables when ``X`` is a dataclass).

The bottom of the package: it also holds what :mod:`maglev_rt.config.rules` and
:mod:`maglev_rt.config.load` share (:class:`ConfigProblem`, :func:`_show`), importing neither.

One piece (over 450 lines): it is the list of every key, one line each, grouped by
section; splitting it would scatter the single source of the defaults.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from maglev_rt.control.plant import MODEL_CHOICES, PlantParams

#: HAL backend names (``hal.backend``); each has its options table ``[hal.<name>]``.
BACKENDS = ("sim", "serial", "can", "daq")
#: Fault kinds of ``hal.sim.fault`` (hal.sim.FAULT_KINDS, plus "none").
SIM_FAULTS = ("none", "stuck", "nan", "out_of_range", "stale", "invalid", "read_error",
              "write_error", "delay")

_SPEC = "maglev_rt.config"  # field-metadata key of a KeySpec (value unchanged by the split)
_SUN_PATH_MAX = 107  # AF_UNIX sun_path holds 108 bytes including the terminating NUL


# --------------------------------------------------------------------------- showing values


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _show(v: Any, width: int | None = 60) -> str:
    """A value as TOML would write it (``true``, ``"sim"``, ``[1, 2]``), at most ``width``
    chars (``None``: all of it, the TOML literal :func:`config_to_toml` writes)."""
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, (int, float)):
        s = repr(v)
    elif isinstance(v, str):
        s = _toml_str(v)
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(_show(x, width) for x in v) + "]"
    elif isinstance(v, dict):
        s = "{" + ", ".join(f"{k} = {_show(x, width)}" for k, x in v.items()) + "}"
    elif dataclasses.is_dataclass(v) and not isinstance(v, type):
        s = _show(config_to_dict(v), width)
    elif v is None:
        s = "(missing)"
    else:
        s = str(v)
    return s if width is None or len(s) <= width else s[:width - 3] + "..."


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The configuration as plain TOML-ready values (tables as dicts, arrays as lists)."""
    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v
    return typing.cast(dict[str, Any], plain(cfg))


# --------------------------------------------------------------------------- problems


@dataclass(frozen=True, slots=True)
class ConfigProblem:
    """One problem found in a configuration.

    Attributes
    ----------
    path : key path, e.g. ``"controller.control_horizon"`` or
        ``"reference.profile[1].r_v"``; ``""`` for a problem with the file itself.
    value : the offending value as read (``None`` when there is none: a missing key, a
        file that is not TOML).
    expected : what would have been accepted, e.g. ``"<= controller.prediction_horizon
        (20)"``.
    message : the sentence shown to the user, e.g. ``"must be <= ... (20)"``.
    """

    path: str
    value: Any
    expected: str
    message: str

    def describe(self, source: str) -> str:
        """One line: ``source: path = value: message``.

        Without a value (a missing key) ``source: path: message``; without a path (the file
        itself) ``source: message``.
        """
        if not self.path:
            return f"{source}: {self.message}"
        if self.value is None:
            return f"{source}: {self.path}: {self.message}"
        return f"{source}: {self.path} = {_show(self.value)}: {self.message}"


def _problem(path: str, value: Any, expected: str, message: str | None = None) -> ConfigProblem:
    return ConfigProblem(path, value, expected, message or f"must be {expected}")


# --------------------------------------------------------------------------- schema helpers

Check = Callable[[Any], str | None]  # value -> what was expected (when it is bad), else None


@dataclass(frozen=True, slots=True)
class KeySpec:
    """What the schema knows about one key besides its type and default."""

    doc: str
    choices: tuple[str, ...] = ()
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    check: Check | None = None
    required: bool = False
    why: str = ""  # why a bound is what it is, in the message of a value beyond it

    def bounds_text(self) -> str:
        ops = ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
        parts = [f"{op} {_show(b)}" for op, b in ops if b is not None]
        return " and ".join(parts)


def key(default: Any, doc: str, **checks: Any) -> Any:
    """A schema key: its default, its documentation (unit and meaning) and its checks, the
    keywords of :class:`KeySpec`.

    For an array of scalars the bounds apply to every element and ``check`` to the whole.
    ``required`` makes the key mandatory (used inside arrays of tables); ``why`` says why a
    bound is what it is (shown with a value beyond it).
    """
    return field(default=default, metadata={_SPEC: KeySpec(doc, **checks)})


def _table(cls: Callable[[], Any], doc: str) -> Any:
    """A schema table: the section ``cls`` (its defaults), documented by ``doc``."""
    return field(default_factory=cls, metadata={_SPEC: KeySpec(doc)})


def _spec(f: dataclasses.Field[Any]) -> KeySpec:
    spec = f.metadata.get(_SPEC)
    return spec if isinstance(spec, KeySpec) else KeySpec("")


def _nonempty(v: str) -> str | None:
    return None if v.strip() else "a non-empty string"


def _unique(v: tuple[Any, ...]) -> str | None:
    return None if len(set(v)) == len(v) else "a list without repeated entries"


def _loopback(v: str) -> str | None:
    try:
        if ipaddress.ip_address(v).is_loopback:
            return None
    except ValueError:
        pass
    return ("a loopback IP address such as \"127.0.0.1\" or \"::1\" (the live-view port has no"
            " authentication; view a remote rig through an SSH tunnel)")


def _rerun_url(v: str) -> str | None:
    if v == "" or re.match(r"^rerun(\+https?)?://[^/\s]+", v):
        return None
    return "\"\" (none) or a Rerun URL such as \"rerun+http://127.0.0.1:9876/proxy\""


def _path(v: str) -> str | None:
    return _nonempty(v) or ("a path without NUL bytes" if "\0" in v else None)


def _socket_path(v: str) -> str | None:
    if v == "":
        return None  # the default, in a private directory
    if not v.strip():
        return "\"\" (the default) or a path"
    if "\0" in v:
        return "a path without NUL bytes"
    if len(os.fsencode(v)) > _SUN_PATH_MAX:
        return f"a path of at most {_SUN_PATH_MAX} bytes (the limit of a UNIX socket address)"
    return None


def _steps(v: tuple[Any, ...]) -> str | None:
    return None if v else "at least one [[reference.profile]] step"


# --------------------------------------------------------------------------- the schema

_WATCHDOG_WHY = "the rig protocol's CONFIG carries a watchdog of 1 to 60000 ms"
#: Longest part of a stop, s: the landing's travel, its timeout, the ramp to the safe value
#: each take at most this (the last two by rules.py), so a stop ends within 15 s, inside the
#: service unit's TimeoutStopSec = 20 s.
STOP_PART_S = 5.0


@dataclass(frozen=True, slots=True)
class RigConfig:
    """Physical parameters of the rig (paper, section 2) and the driver's limits."""

    m_kg: float = key(0.0212, "Sphere mass, kg.", gt=0)
    g_m_per_s2: float = key(9.8, "Gravitational acceleration, m/s^2.", gt=0)
    y0_v: float = key(-7.47, "Sensor offset y0 of y = gamma*h + y0, V (reading at zero gap).")
    gamma_v_per_m: float = key(328.0, "Sensor gain gamma, V per m of air gap.", gt=0)
    i0_a: float = key(0.514, "Coil-driver current at u = 0 (i = rho_i*u + i0), A.")
    rho_i_a_per_v: float = key(0.166, "Coil-driver gain rho_i, A/V.", gt=0)
    k_n_m2_per_a2: float = key(1.2e-4, "Magnet gain K of f = K i^2 / h^2, N m^2/A^2.", gt=0)
    u_min_v: float = key(-3.0, "Lowest coil-driver voltage, V (-3 V = no current). Every"
                         " written voltage is saturated to [u_min_v, u_max_v].")
    u_max_v: float = key(5.0, "Highest coil-driver voltage, V (the driver saturates).")
    slew_v_per_s: float = key(50.0, "Fastest change of u the driver can follow, V/s. Every"
                              " written voltage is rate-limited to it (>= (u_max_v -"
                              " u_min_v) / 5 s).", gt=0)

    def plant_params(self) -> PlantParams:
        """The physical parameters as :class:`maglev_rt.control.plant.PlantParams`."""
        return PlantParams(
            m_kg=self.m_kg, g_m_per_s2=self.g_m_per_s2, y0_v=self.y0_v,
            gamma_v_per_m=self.gamma_v_per_m, i0_a=self.i0_a,
            rho_i_a_per_v=self.rho_i_a_per_v, k_n_m2_per_a2=self.k_n_m2_per_a2,
        )


@dataclass(frozen=True, slots=True)
class SimConfig:
    """Options of the simulated rig (backend "sim")."""

    actuator: str = key("continuous-slew", "How the simulated driver limits the rate of u:"
                        " continuously within the period (like the analog driver), or once"
                        " per sample.", choices=("continuous-slew", "per-sample-limiter"))
    noise_std_v: float = key(0.0, "Standard deviation of white Gaussian noise on the simulated"
                             " sensor, V (0.01 in the paper's section 5.4).", ge=0)
    seed: int = key(0, "Seed of the noise generator (same seed, same run).", ge=0)
    k_scale: float = key(1.0, "Factor on the simulated plant's K; the controller's model keeps"
                         " the nominal K (0.9 is the mismatch of section 5.3).", gt=0)
    i0_scale: float = key(1.0, "Factor on the simulated driver's bias current i0 (the"
                          " controller's model keeps the nominal i0).", ge=0)
    sensor_gain: float = key(1.0, "The simulated sensor reads sensor_gain * y + sensor_offset_v"
                             " (a calibration off by a gain about 0 V and an offset).", gt=0)
    sensor_offset_v: float = key(0.0, "Offset of the simulated sensor's reading, V (see"
                                 " sensor_gain).")
    input_delay_s: float = key(0.0, "Time from a write to the simulated driver acting on it, s"
                               " (extra input delay).", ge=0, le=0.1)
    sensor_min_v: float = key(-10.0, "Lowest reading the simulated sensor reports, V.")
    sensor_max_v: float = key(10.0, "Highest reading the simulated sensor reports, V.")
    floor_y_v: float = key(2.5, "Sensor reading with the sphere resting on its support"
                           " (the largest gap), V.")
    initial_y_v: float = key(0.0, "Position of the sphere, at rest, at the start, V.")
    start_input: str = key("model", "The input the simulated driver holds at the start, with the"
                           " sphere at initial_y_v: the model's equilibrium (\"model\", the"
                           " paper's start: a mismatched plant moves at once) or the simulated"
                           " plant's own (\"plant\": held there, as by a controller already"
                           " flying it).", choices=("model", "plant"))
    max_step_s: float = key(0.0005, "Largest integration step of the simulated plant, s"
                          " (>= loop.period_s / 10000).", gt=0)
    watchdog_s: float = key(0.05, "The simulated rig's watchdog, s (0: none): with no command"
                            " for longer, the coil goes off and the next read faults, as on"
                            " the rig (rig_watchdog_s of the serial and CAN links).",
                            ge=0, le=60.0, why="a rig's watchdog is at most 60 s")
    fault: str = key("none", "Rehearse a fault (docs/faults.md): a frozen sensor, NaN readings,"
                     " readings out of range, stale or invalid samples, read or write errors,"
                     " or late samples; \"none\" for a healthy rig.", choices=SIM_FAULTS)
    fault_after_s: float = key(1.0, "When the fault starts, s after the start of the run"
                               " (counted in loop periods).", ge=0)
    fault_duration_s: float = key(0.0, "How long the fault lasts, s; 0: until the end.", ge=0)
    fault_value_v: float = key(0.0, "The reading of a \"stuck\" sensor (0: the last reading"
                               " before the fault, to the last bit) or of an \"out_of_range\""
                               " fault (0: hal.sim.sensor_max_v + 1), V.")
    fault_delay_s: float = key(0.02, "How old the samples of a \"delay\" fault are, s.",
                               gt=0, le=1)


@dataclass(frozen=True, slots=True)
class SerialConfig:
    """Options of the serial-line rig (backend "serial")."""

    port: str = key("/dev/ttyACM0", "Serial device path, or a pyserial URL (loop://,"
                    " socket://HOST:PORT) for tests and the rig emulator.", check=_path)
    baudrate: int = key(1_000_000, "Line speed, bit/s (8N1, no flow control; a pty or"
                        " USB CDC ignores it).", gt=0)
    read_timeout_s: float = key(0.002, "Longest wait for a sample frame in one read, s"
                                " (< loop.period_s).", gt=0)
    write_timeout_s: float = key(0.002, "Longest wait to send a command frame, s"
                                 " (< loop.period_s).", gt=0)
    rig_watchdog_s: float = key(0.05, "Rig-side watchdog, s: the rig drives the coil to its"
                                " safe value when no valid command arrives within this time"
                                " (> loop.period_s).", ge=0.001, le=60,
                                why=_WATCHDOG_WHY)
    low_latency: str = key("require", "A USB-serial adapter whose latency timer stays above"
                           " 1 ms at open (an FTDI's is 16 ms: the loop gets its samples in"
                           " bursts and faults): refuse to start, naming the command that"
                           " fixes it, warn and go on, or do not probe. The daemon writes 1"
                           " where it may (docs/99-maglev-rt-serial.rules does it at plug-in).",
                           choices=("require", "warn", "ignore"))


@dataclass(frozen=True, slots=True)
class CanConfig:
    """Options of the CAN-bus rig (backend "can")."""

    interface: str = key("socketcan", "python-can interface name (socketcan on a Linux rig).",
                         check=_nonempty)
    channel: str = key("can0", "python-can channel, e.g. can0 (udp_multicast: GROUP[:PORT],"
                       " e.g. 239.74.163.2:43113, a port per rig on one machine).",
                       check=_nonempty)
    bitrate: int = key(500000, "Bus bit rate, bit/s.", gt=0)
    node_id: int = key(1, "The rig's node id on the bus, 1..12 (frame ids 0x680 + 8 (node - 1)"
                       " + 0..5).", ge=1, le=12)
    read_timeout_s: float = key(0.002, "Longest wait for a sample frame in one read, s"
                                " (< loop.period_s).", gt=0)
    rig_watchdog_s: float = key(0.05, "Rig-side watchdog, s: the rig drives the coil to its"
                                " safe value when no valid command arrives within this time"
                                " (> loop.period_s).", ge=0.001, le=60,
                                why=_WATCHDOG_WHY)
    listen_s: float = key(0.02, "Before starting, listen this long for another host's"
                          " commands to the node (any: refuse to start, exit 3), s.", ge=0,
                          le=1)


_DAQ_GAIN_WHY = "a gain beyond 10 (or a tenth of the range and less) is a wiring fault"


def _daq_gain(v: float) -> str | None:
    return None if abs(v) >= 0.1 else "a gain of magnitude 0.1..10 (its sign: the wiring's)"


def _deadman(v: float) -> str | None:
    return None if v == 0 or v >= 0.01 else ("0 (no dead-man) or >= 0.01 s (it polls every"
                                             " deadman_s / 5)")


@dataclass(frozen=True, slots=True)
class DaqConfig:
    """Options of a DAQ card driven through Comedi (backend "daq")."""

    device: str = key("/dev/comedi0", "Comedi device file of the card.", check=_path)
    ai_subdevice: int = key(0, "Analog-input subdevice (reads the sensor y).", ge=0)
    ai_channel: int = key(0, "Analog-input channel.", ge=0)
    ai_range: int = key(0, "Analog-input range index (in the card's range table).", ge=0)
    aref: str = key("ground", "Analog reference of the input: single-ended to ground or to"
                    " common, differential, or other.",
                    choices=("ground", "common", "diff", "other"))
    ao_subdevice: int = key(1, "Analog-output subdevice (drives the coil driver).", ge=0)
    ao_channel: int = key(0, "Analog-output channel.", ge=0)
    ao_range: int = key(1, "Analog-output range index (in the card's range table).", ge=0)
    ao_offset_v: float = key(5.0, "Added to the control voltage u before the card, V"
                             " (card output = u + ao_offset_v).")
    ao_min_v: float = key(0.0, "Lowest card output, V (the output is clamped to it).")
    ao_max_v: float = key(10.0, "Highest card output, V (the output is clamped to it).")
    ai_gain: float = key(1.0, "Sensor volts per card input volt: y = ai_gain * input +"
                         " ai_offset_v (negative: an inverting stage; `maglev-rt calibrate`"
                         " measures it).", check=_daq_gain, ge=-10, le=10, why=_DAQ_GAIN_WHY)
    ai_offset_v: float = key(0.0, "Added to the scaled card input, V (see ai_gain).", ge=-10,
                             le=10, why="the card's inputs span at most +-10 V")
    ao_gain: float = key(1.0, "Card output volts per control volt: card output = ao_gain * u +"
                         " ao_offset_v (negative: an inverting driver input).",
                         check=_daq_gain, ge=-10, le=10, why=_DAQ_GAIN_WHY)
    heartbeat_subdevice: int = key(3, "Digital-output subdevice of the heartbeat line"
                                   " (PCI-1711: 3).", ge=0)
    heartbeat_channel: int = key(-1, "Digital-output channel toggled by every due write, for"
                                 " the hardware monostable that enables the coil driver"
                                 " (docs/daq-wiring.md); -1: no heartbeat line.", ge=-1)
    heartbeat_hz: float = key(100.0, "Heartbeat square-wave frequency, Hz (at most one toggle"
                              " per write: 100 Hz toggles every 5 ms cycle).", ge=1, le=1000,
                              why="the monostable's time constant must exceed half its period"
                              " plus a cycle (74HC123: ~20 ms at 100 Hz); below 1 Hz a dead"
                              " daemon leaves the coil driven for seconds, above 1 kHz every"
                              " write of any loop toggles")
    deadman_s: float = key(0.05, "No write for this long (or the daemon's death): the dead-man"
                           " process drives the coil to safety.safe_u_v, s; 0: no dead-man.",
                           ge=0, le=1, check=_deadman,
                           why="above 1 s a stopped daemon leaves the coil driven for"
                           " seconds")


@dataclass(frozen=True, slots=True)
class HalConfig:
    """The device: which backend, and the options of each (only the chosen one is used)."""

    backend: str = key("sim", "Device backend: the simulated rig, or a real rig over a serial"
                       " line, CAN, or a DAQ card. Its options are in [hal.<backend>].",
                       choices=BACKENDS)
    sim: SimConfig = _table(SimConfig, "Simulated rig: nonlinear plant (eq. 3), driver, sensor"
                            " noise.")
    serial: SerialConfig = _table(SerialConfig, "Real rig over a serial line.")
    can: CanConfig = _table(CanConfig, "Real rig over CAN.")
    daq: DaqConfig = _table(DaqConfig, "Real rig through a DAQ card (Comedi).")


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """The MPC controller (paper, section 3)."""

    model: str = key("paper", "Prediction model: eq. (18) as printed (exists only for"
                     " y_bar_v = 0 and a 5 ms period), derived from [rig] for any y_bar_v"
                     " and period, or scheduled: a bank of derived models over the envelope"
                     " (every schedule_spacing_v), the one nearest the reference predicting.",
                     choices=(*MODEL_CHOICES, "scheduled"))
    y_bar_v: float = key(0.0, "Operating point of the linearisation (sensor voltage), V"
                         " (model = \"scheduled\": only for the estimator's model).")
    schedule_spacing_v: float = key(0.25, "model = \"scheduled\": spacing of the operating"
                                    " points of the bank over the safety envelope"
                                    " (within the output limits; at most 64 points), V.",
                                    gt=0)
    schedule_by: str = key("reference", "model = \"scheduled\": what picks the predicting"
                           " model: the reference (switches once per setpoint change, no"
                           " chattering on noise), or the measured gap (switches through the"
                           " transient).", choices=("reference", "measured"))
    prediction_horizon: int = key(20, "Prediction horizon N, samples (longer than 200 does"
                                  " not solve within a period).", ge=1, le=200)
    control_horizon: int = key(4, "Control horizon M, samples (<= N; no moves after M).",
                               ge=1, le=20)  # a warm solve still fits at N = 200
    rho: float = key(8.0, "Weight rho of the squared moves du^2 against the squared tracking"
                     " error in the cost, dimensionless (the paper's 1 is faster, 8 holds a"
                     " mismatched, noisy, delayed rig: docs/robustness.md).", gt=0)
    eta: float = key(0.0, "Weight eta of the integrated tracking error (integral action,"
                     " eqs. 14-17), dimensionless; 0 disables integral action.", ge=0)
    rate_constraint: bool = key(True, "Put the driver's rate limit into the QP:"
                                " |du| <= rig.slew_v_per_s * loop.period_s (section 5.2).")
    input_constraint: bool = key(True, "Put the saturation [rig.u_min_v, rig.u_max_v] into"
                                 " the QP.")
    output_constraint: str = key("soft", "Predicted-output limits [y_min_v, y_max_v] in the QP:"
                                 " soft (exact penalty on a slack, never infeasible), hard, or"
                                 " off.", choices=("soft", "hard", "off"))
    prediction: str = key("conditioned", "Variables of the condensed QP: conditioned (the"
                          " unstable mode's amplitude at the end of the control horizon"
                          " replaces the last move, so the Hessian stays well-conditioned at"
                          " long horizons; the same optimum) or plain (the moves themselves,"
                          " eq. 11 as printed; loses the optimum to rounding beyond N ~ 50, and"
                          " N is refused beyond ln(2000) / ln(the unstable eigenvalue): 51 at"
                          " 5 ms).",
                          choices=("conditioned", "plain"))
    y_min_v: float = key(-2.0, "Lowest predicted output allowed, V.")
    y_max_v: float = key(2.0, "Highest predicted output allowed, V.")
    slack_weight: float = key(1e4, "Exact-penalty weight of the output-limit slack (soft"
                              " limits), per V.", gt=0)
    solver: str = key("piqp", "QP solver: piqp (interior point) or daqp (dual active set).",
                      choices=("piqp", "daqp"))
    warm_start: bool = key(True, "Start each solve from the previous sample's active set.")
    qp_max_iter: int = key(30, "Iteration cap of one QP solve (piqp has no time limit; the"
                           " deadline monitor times it).", ge=1)
    u_prev_source: str = key("applied", "What the controller takes as u[k-1]: the voltage"
                             " actually written (after the actuator limits), or its own last"
                             " command.", choices=("applied", "command"))
    anti_windup: bool = key(True, "Conditional integration of z (eta > 0): z integrates only in"
                            " running cycles whose solved move is applied and not held by"
                            " the actuator limits (saturation or a full slew step); frozen"
                            " during fallback, landing and ramp-down. false: z integrates on"
                            " every solve.")


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """The state estimate x_hat = [y, dy/dt] the controller starts from."""

    kind: str = key("kalman", "A Kalman filter on the linear model (with disturbance: offset-"
                    "free, docs/robustness.md), the paper's numerical derivative of y, or"
                    " (simulated rig only) \"oracle\": the simulated plant's true, noise-free"
                    " [y, dy/dt], as the paper's sections 5.1-5.3 assume.",
                    choices=("derivative", "kalman", "oracle"))
    measurement_std_v: float = key(0.01, "Kalman: standard deviation of the sensor noise, V.",
                                   gt=0)
    process_std_v_per_s2: float = key(200.0, "Kalman: standard deviation of the process"
                                      " noise on the acceleration, V/s^2 (larger: less lag,"
                                      " more noise in u; docs/robustness.md).", gt=0)
    disturbance: bool = key(True, "Kalman: also estimate a constant input disturbance"
                            " (offset-free tracking: zero steady-state error under a constant"
                            " mismatch of K, i0 or the sensor); ignored by the other kinds.")
    disturbance_std_v: float = key(0.003, "Kalman: random-walk standard deviation of the"
                                   " disturbance per sample, V (how fast d is learnt: K x 0.9"
                                   " leaves 3 mV after 0.5 s, 0.001 leaves 87 mV).", gt=0)


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """The fixed-rate loop and the real-time knobs (each warns once when not permitted)."""

    period_s: float = key(0.005, "Control period T, s (5 ms in the paper).", ge=1e-4, lt=1,
                          why="a cycle reads, estimates, solves a QP and writes; a virtual"
                          " second is at most 10000 cycles")
    clock_source: str = key("auto", "What paces the loop: \"rig\" (each cycle starts when the"
                            " rig's sample arrives and its deadline phase-locks to the"
                            " arrivals; serial and CAN), \"host\" (fixed deadlines on the"
                            " host clock; the read waits up to read_timeout_s), or \"auto\""
                            " (rig for serial and CAN, host otherwise).",
                            choices=("auto", "host", "rig"))
    rig_lead_s: float = key(0.0005, "With the rig clock: how long before a sample is due the"
                            " loop starts waiting for it, s (< period_s; absorbs arrival"
                            " jitter).", ge=0)
    wake: str = key("sleep-spin", "How the loop waits for its next period: sleep to the"
                    " deadline, or sleep to spin_s before it and then busy-wait (less"
                    " lateness, one busy core).", choices=("sleep", "sleep-spin"))
    spin_s: float = key(0.0002, "Busy-wait before each deadline with wake = \"sleep-spin\","
                        " s (< period_s).", ge=0)
    sleep_slice_s: float = key(0.0001, "Longest single sleep while the loop waits, s; a longer"
                               " wait is slept in slices of this length (0: one sleep), and"
                               " so is the rig clock's wait for the sample. On a virtual"
                               " machine whose idle vCPU wakes slowly, slices keep the cycle"
                               " after the wait fast for a few % of a core (BENCHMARKS.md).",
                               ge=0)
    prewarm: bool = key(True, "With wake = \"sleep-spin\": when the sleep ends, run the QP's"
                        " certificate once on the previous data before spinning, so the cycle"
                        " starts with warm caches.")
    cpu_dma_latency_us: int = key(-1, "Hold /dev/cpu_dma_latency at this value while the loop"
                                  " runs, us: no CPU idles in a state slower to leave (0: the"
                                  " CPUs poll instead of halting, as cyclictest does; costs"
                                  " power); -1 leaves it. maglev-rt tune-host measures it.",
                                  ge=-1)
    timer_slack_ns: int = key(1, "Timer slack of the control thread (PR_SET_TIMERSLACK), ns;"
                              " 0 leaves the system default.", ge=0)
    sched_fifo: bool | str = key("auto", "Run the control thread under SCHED_FIFO: \"auto\""
                                 " when permitted (root, CAP_SYS_NICE or an rtprio limit),"
                                 " else one warning and the normal scheduler; true: the"
                                 " same, asked for explicitly; false: the normal scheduler.",
                                 choices=("auto",))
    fifo_priority: int = key(50, "SCHED_FIFO priority.", ge=1, le=99)
    cpu_affinity: tuple[int, ...] = key((), "CPUs to pin the daemon to, e.g. [1]; [] leaves"
                                        " the affinity as it is.", ge=0, check=_unique)
    mlockall: bool = key(False, "Lock all memory (mlockall) so page faults cannot stall the"
                         " loop (needs CAP_IPC_LOCK).")
    gc_freeze: bool = key(True, "Collect and freeze the garbage collector's objects before"
                          " the loop starts (gc.freeze).")
    status_interval_s: float = key(1.0, "Interval of the one-line status print, s.", gt=0)
    switch_interval_s: float = key(0.0002, "Python's thread switch interval"
                                   " (sys.setswitchinterval), s: how long another thread may"
                                   " keep the GIL when the control thread wakes (Python's"
                                   " default is 0.005 s, a whole period).", gt=0, le=0.01)


@dataclass(frozen=True, slots=True)
class DeadlineConfig:
    """The deadline monitor: budgets and the fault streak."""

    compute_budget_fraction: float = key(0.6, "Budget of one cycle's work (read to write), as"
                                         " a fraction of loop.period_s.", gt=0, le=1)
    qp_budget_fraction: float = key(0.4, "Budget of the QP solve, as a fraction of"
                                    " loop.period_s (<= compute_budget_fraction); a later or"
                                    " failed solve is replaced by the fallback move.",
                                    gt=0, le=1)
    fault_after_misses: int = key(10, "Consecutive deadline misses or solver failures that"
                                  " make a fault.", ge=1)


@dataclass(frozen=True, slots=True)
class SafetyConfig:
    """Fault limits and the safe state (supervisor)."""

    y_min_v: float = key(-2.0, "Lower edge of the envelope of the measured gap, V (leaving"
                         " [y_min_v, y_max_v] is a fault).")
    y_max_v: float = key(2.0, "Upper edge of the envelope of the measured gap, V.")
    envelope_samples: int = key(3, "Consecutive samples outside the envelope that make a"
                                " fault.", ge=1)
    bad_sensor_samples: int = key(3, "Consecutive NaN or out-of-range sensor samples that make"
                                  " a fault.", ge=1)
    stale_timeout_s: float = key(0.02, "Longest time without a fresh sample before a fault, s"
                                 " (> loop.period_s).", gt=0)
    safe_u_v: float = key(-3.0, "Coil voltage of the safe state, V (-3 V: no current).")
    landing_y_v: float = key(1.5, "On a stop or a deadline fault the sphere is first lowered"
                             " under control to here, then the coil ramps to safe_u_v, V.")
    landing_tolerance_v: float = key(0.05, "Landed when |y - landing_y_v| is below this, V.",
                                     gt=0)
    landing_timeout_s: float = key(2.0, "Time a landing may take beyond what its reference"
                                   " needs (distance to landing_y_v / landing_rate_v_per_s),"
                                   " s; then the ramp starts anyway.", gt=0, le=STOP_PART_S,
                                   why="a stop (landing, then the ramp) ends within 15 s,"
                                   " inside the service unit's TimeoutStopSec = 20 s")
    landing_rate_v_per_s: float = key(1.0, "How fast the reference moves to landing_y_v while"
                                      " landing, V/s (>= the envelope's width / 5 s).", gt=0)
    sensor_min_v: float = key(-10.0, "Lowest valid sensor reading, V; below it (or NaN) a"
                              " sample is bad.")
    sensor_max_v: float = key(10.0, "Highest valid sensor reading, V.")
    start_timeout_s: float = key(1.0, "Longest wait in the starting state: for the rig's first"
                                 " valid sample (none: exit 3, rig not answering), then for"
                                 " one inside the envelope (or, with start = \"capture\","
                                 " below it) before a fault, s; also the time a capture may"
                                 " take beyond what its reference needs.", gt=0)
    stuck_samples: int = key(20, "Consecutive fresh readings equal to the last bit that make a"
                             " stuck sensor when the sensor showed noise before (3 do when"
                             " the model says the coil should have moved the sphere; <= 1 s"
                             " of periods).", ge=2)
    stuck_motion_v: float = key(0.1, "Motion the model predicts from the input applied since"
                                " the reading froze (over stuck_samples periods) that a stuck"
                                " reading must have shown, V (a noise-free rig's reading"
                                " freezes legitimately between two LSBs while the controller"
                                " nudges the coil: up to about 0.03 V measured).", gt=0)
    implausible_window_samples: int = key(20, "Window of the innovation test: samples over"
                                          " which the measurement minus the model's"
                                          " prediction from the applied input is averaged"
                                          " (<= 1 s of periods).", ge=1)
    implausible_innovation_v: float = key(0.1, "Mean magnitude of the innovation over the"
                                          " window that makes an implausible reading, V (the"
                                          " paper's 0.01 V noise gives about 0.02; a sphere"
                                          " thrown 1.6 V off the operating point by a starved"
                                          " loop about 0.06).", gt=0)
    implausible_jump_v: float = key(0.2, "One innovation larger than this is a reading that"
                                    " jumped (a sensor stuck at another value): a fault at"
                                    " once, V (the innovation's rms is about 1.35 x the sensor"
                                    " noise; at 0.02 V of noise the largest of 2,100 samples is"
                                    " about 0.12 V, 0.158 V on a rig with K 20 % strong:"
                                    " docs/robustness.md).", gt=0)
    max_sample_age_s: float = key(0.012, "Oldest a sample may be when the loop uses it (rig"
                                  " links: from the rig's clock), s; older for"
                                  " bad_sensor_samples samples in a row is a fault.", gt=0)
    rig_u_tolerance_v: float = key(0.3, "Largest difference between the input the rig reports"
                                   " applying and the ones written (in the last three"
                                   " periods) or the rig's slew toward them, V.", gt=0)
    rig_mismatch_samples: int = key(10, "Samples in a row the rig may report another input"
                                    " than written, or not armed, before a fault.", ge=1)
    start: str = key("capture", "How the run starts: \"capture\" lifts a sphere resting on"
                     " its support (a reading below the envelope, y > y_max_v) into the first"
                     " reference value under the capture law, then hands over to the MPC;"
                     " \"wait\" waits for a reading inside the envelope (the sphere held"
                     " there by hand).", choices=("capture", "wait"))
    capture_rate_v_per_s: float = key(0.5, "How fast the capture reference moves from the"
                                      " resting position to the first reference value, V/s.",
                                      gt=0)
    capture_bandwidth_rad_per_s: float = key(20.0, "Closed-loop poles of the capture law (all"
                                             " three at -p), rad/s.", gt=0)
    setpoint_margin_v: float = key(0.4, "Setpoints (ctl setpoint and the reference profile)"
                                   " must keep this distance from the envelope's edges, V: the"
                                   " default controller's overshoot on a mismatched, noisy rig"
                                   " stays inside it (docs/robustness.md).", ge=0)


@dataclass(frozen=True, slots=True)
class ReferenceStep:
    """One step of the reference profile."""

    t_s: float = key(0.0, "Start of the step, s since the start of the run.", ge=0,
                     required=True)
    r_v: float = key(0.0, "Reference sensor voltage from t_s on, V.", required=True)


_DEFAULT_PROFILE = (ReferenceStep(0.0, 0.0), ReferenceStep(1.0, 0.2),
                    ReferenceStep(4.0, -0.2), ReferenceStep(7.0, 0.0))


def _band(v: tuple[float, ...]) -> str | None:
    if len(v) == 2 and 0.0 < v[0] < v[1]:
        return None
    return "two frequencies [f_low_hz, f_high_hz] with 0 < f_low_hz < f_high_hz"


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """The reference r: steps, or an excitation signal about an operating point (`maglev-rt
    ctl setpoint` overrides either)."""

    kind: str = key("steps", "The reference: the steps of [[reference.profile]], or an"
                    " excitation for identification (closed loop, the MPC stays in charge):"
                    " a pseudo-random binary signal, a sine, or a chirp (frequency sweep),"
                    " each operating_point_v +- amplitude_v from start_s for duration_s, the"
                    " operating point before and after.",
                    choices=("steps", "prbs", "sine", "chirp"))
    profile: tuple[ReferenceStep, ...] = key(
        _DEFAULT_PROFILE, "Steps of the reference (kind = \"steps\"): from t_s on the"
        " reference is r_v. The first step starts at t_s = 0, t_s strictly increasing.",
        check=_steps)
    repeat: bool = key(False, "Repeat the profile; a cycle ends at the last step's t_s (the"
                       " last step marks the end and takes the place of the first); with an"
                       " excitation, a cycle is start_s + duration_s.")
    operating_point_v: float = key(0.0, "Excitation: the level the signal moves about, V.")
    amplitude_v: float = key(0.2, "Excitation: amplitude about operating_point_v, V (the"
                             " signal stays within operating_point_v +- amplitude_v).", gt=0)
    band_hz: tuple[float, ...] = key((0.5, 5.0), "Excitation band [f_low_hz, f_high_hz], Hz:"
                                     " prbs switches at most every 1/(2 f_high) s and holds"
                                     " at most 1/(2 f_low) s; chirp sweeps from f_low to"
                                     " f_high (log); f_high below the Nyquist frequency.",
                                     gt=0, check=_band)
    frequency_hz: float = key(1.0, "Excitation: frequency of the sine, Hz (below the Nyquist"
                              " frequency).", gt=0)
    start_s: float = key(1.0, "Excitation: time at the operating point before the signal"
                         " starts, s.", ge=0)
    duration_s: float = key(20.0, "Excitation: length of the signal, s.", gt=0)
    seed: int = key(0, "Excitation: seed of the prbs (same seed, same signal).", ge=0)
    rate_limit_v_per_s: float = key(5.0, "A step (of the profile, or a ctl setpoint) larger"
                                    " than max_jump_v jumps max_jump_v, then ramps the rest at"
                                    " this rate, V/s (0: every step as it is; not applied to an"
                                    " excitation).", ge=0)
    max_jump_v: float = key(0.5, "The largest change of the reference taken at once (see"
                            " rate_limit_v_per_s), V.", ge=0)


@dataclass(frozen=True, slots=True)
class ControlConfig:
    """The control socket of `maglev-rt ctl` (status, setpoint, stop)."""

    socket_path: str = key("", "UNIX-domain socket path (mode 0600, removed on exit); a"
                           " relative path is relative to the working directory. \"\": ctl.sock"
                           " in a private directory (created 0700, refused if another user"
                           " owns it): $XDG_RUNTIME_DIR/maglev-rt/, else /run/maglev-rt/ for"
                           " root, else /tmp/maglev-rt-<uid>/.", check=_socket_path)


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """Telemetry: a preallocated ring drained by a writer thread to Rerun."""

    enabled: bool = key(True, "Telemetry at all (false: no recording and no live view).")
    record: bool = key(True, "Write a Rerun recording (.rrd) of the run into record_dir.")
    record_dir: str = key("runs", "Directory of the recordings (relative to the working"
                          " directory; created when missing).", check=_path)
    grpc: bool = key(True, "Serve the live view over Rerun's gRPC at bind_ip:grpc_port.")
    grpc_port: int = key(9876, "TCP port of the live view (0: any free port, printed at"
                         " start).", ge=0, le=65535)
    bind_ip: str = key("127.0.0.1", "Address the live view binds to (loopback only).",
                       check=_loopback)
    connect_url: str = key("", "Also stream to a viewer already running at this URL, e.g."
                           " rerun+http://127.0.0.1:9876/proxy (\"\": none).", check=_rerun_url)
    ring_capacity: int = key(4096, "Rows of the telemetry ring (one row per cycle).", ge=1,
                             le=65535, why="the statistics ring it reads keeps 65536 rows")
    drain_interval_s: float = key(0.05, "How often the writer thread drains the ring, s.",
                                  ge=0.001, why="the writer wakes at most 1000 times a second")
    max_file_mb: float = key(1024.0, "Start the next numbered file of the recording once the"
                             " current one reaches this size, MB (0: no size limit).", ge=0)
    rotate_s: float = key(0.0, "Start the next numbered file of the recording after this"
                          " long, s (0: no time limit).", ge=0)
    keep_files: int = key(0, "Keep at most this many .rrd files in the recording's directory,"
                          " deleting the oldest first (0: keep all).", ge=0)
    writer_start_timeout_s: float = key(60.0, "Longest wait for the telemetry writer process"
                                        " to set up, s (before the device opens); a writer not"
                                        " ready by then is a warning: the run goes on without"
                                        " telemetry, every row counted as dropped.", gt=0)


@dataclass(frozen=True, slots=True)
class Config:
    """The whole configuration; ``Config()`` is the default (the shipped config.toml)."""

    rig: RigConfig = _table(RigConfig, "The rig's physical parameters (paper, section 2) and the"
                            " driver's limits.")
    hal: HalConfig = _table(HalConfig, "Hardware abstraction: which device, and its options.")
    controller: ControllerConfig = _table(ControllerConfig, "MPC controller (section 3); the"
                                          " paper's horizons N = 20, M = 4 (its rho = 1: the"
                                          " paper profile of tools/paper_scenarios.py).")
    estimator: EstimatorConfig = _table(EstimatorConfig, "State estimate [y, dy/dt, d]"
                                        " (offset-free: the Kalman filter's disturbance d).")
    loop: LoopConfig = _table(LoopConfig, "Fixed-rate loop and real-time knobs.")
    deadline: DeadlineConfig = _table(DeadlineConfig, "Deadline monitor.")
    safety: SafetyConfig = _table(SafetyConfig, "Safety supervisor: fault limits and the safe"
                                  " state.")
    reference: ReferenceConfig = _table(ReferenceConfig, "Reference profile.")
    control: ControlConfig = _table(ControlConfig, "Control socket of `maglev-rt ctl`.")
    telemetry: TelemetryConfig = _table(TelemetryConfig, "Telemetry (Rerun).")
