"""The daemon's configuration: TOML -> frozen typed dataclasses, every problem at once.

The schema *is* the dataclasses below. Each key is one line, ``name: type = key(default,
doc, checks...)``; its type comes from the annotation, its unit and meaning from ``doc``
(which also becomes the key's comment in ``config.toml`` and in :func:`config_to_toml`),
and its single-value checks (``choices``, ``ge``/``gt``/``le``/``lt``, ``check``) from the
metadata. A nested dataclass is a TOML table, ``tuple[X, ...]`` an array (an array of
tables when ``X`` is a dataclass). Parsing walks this schema generically; rules that
relate several keys are small functions registered with :func:`_rule` at the end. Adding
a key is one line, plus a rule if it constrains another key.

Validation follows mopidy's config schema: the whole file is checked, every problem is
reported with its key path, the bad value and what was expected, unknown keys are
rejected with the near-miss suggestion (``did you mean `prediction_horizon`?``), or with
the section the key belongs to when it was put in the wrong one. Types are strict: a
boolean is not an integer, a quoted number is not a number, an integer is accepted where a
float is expected. A cross-field rule runs only when the keys it reads were themselves
valid, so one mistake gives one message.

Every key has a default: an empty file is valid and gives :class:`Config` ``()``, and the
shipped ``config.toml`` restates the defaults.
"""

from __future__ import annotations

import dataclasses
import difflib
import ipaddress
import math
import os
import re
import textwrap
import tomllib
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from maglev_rt.plant import (
    MODEL_CHOICES,
    PAPER_PERIOD_S,
    PAPER_Y_BAR_V,
    PlantParams,
    equilibrium_u_v,
)

__all__ = [
    "BACKENDS",
    "Config",
    "ConfigError",
    "ConfigProblem",
    "config_to_dict",
    "config_to_toml",
    "format_effective",
    "load_config",
    "parse_config",
]

#: HAL backend names (``hal.backend``); each has its options table ``[hal.<name>]``.
BACKENDS = ("sim", "serial", "can", "daq")

_SPEC = "maglev_rt.config"
_BAD: Any = object()  # a value that failed its checks (a problem was recorded)
_SUN_PATH_MAX = 107  # AF_UNIX sun_path holds 108 bytes including the terminating NUL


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


class ConfigError(Exception):
    """The configuration could not be loaded; :attr:`problems` lists every reason.

    ``str()`` gives one line per problem, each starting with the source (file name).
    """

    def __init__(self, problems: list[ConfigProblem], source: str) -> None:
        self.problems = problems
        self.source = source
        super().__init__("\n".join(p.describe(source) for p in problems))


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

    def bounds_text(self) -> str:
        ops = ((">=", self.ge), (">", self.gt), ("<=", self.le), ("<", self.lt))
        parts = [f"{op} {_show(b)}" for op, b in ops if b is not None]
        return " and ".join(parts)


def key(default: Any, doc: str, *, choices: tuple[str, ...] = (), ge: float | None = None,
        gt: float | None = None, le: float | None = None, lt: float | None = None,
        check: Check | None = None, required: bool = False) -> Any:
    """A schema key: its default, its documentation (unit and meaning) and its checks.

    For an array of scalars the bounds apply to every element and ``check`` to the whole.
    ``required`` makes the key mandatory (used inside arrays of tables).
    """
    spec = KeySpec(doc, choices, ge, gt, le, lt, check, required)
    return field(default=default, metadata={_SPEC: spec})


def _doc(doc: str) -> dict[str, KeySpec]:
    """Field metadata documenting a schema table (``field(default_factory=X, metadata=...)``)."""
    return {_SPEC: KeySpec(doc)}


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


def _socket_path(v: str) -> str | None:
    if not v.strip():
        return "a non-empty path"
    if len(os.fsencode(v)) > _SUN_PATH_MAX:
        return f"a path of at most {_SUN_PATH_MAX} bytes (the limit of a UNIX socket address)"
    return None


def _steps(v: tuple[Any, ...]) -> str | None:
    return None if v else "at least one [[reference.profile]] step"


# --------------------------------------------------------------------------- the schema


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
                              " written voltage is rate-limited to it.", gt=0)

    def plant_params(self) -> PlantParams:
        """The physical parameters as :class:`maglev_rt.plant.PlantParams`."""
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
    sensor_min_v: float = key(-10.0, "Lowest reading the simulated sensor reports, V.")
    sensor_max_v: float = key(10.0, "Highest reading the simulated sensor reports, V.")
    floor_y_v: float = key(2.5, "Sensor reading with the sphere resting on its support"
                           " (the largest gap), V.")
    initial_y_v: float = key(0.0, "Position of the sphere, at rest, at the start, V.")
    max_step_s: float = key(0.0005, "Largest integration step of the simulated plant, s.", gt=0)


@dataclass(frozen=True, slots=True)
class SerialConfig:
    """Options of the serial-line rig (backend "serial")."""

    port: str = key("/dev/ttyACM0", "Serial device path, or a pyserial URL (loop://,"
                    " socket://HOST:PORT) for tests and the rig emulator.", check=_nonempty)
    baudrate: int = key(115200, "Line speed, bit/s.", gt=0)
    read_timeout_s: float = key(0.002, "Longest wait for a sample frame in one read, s"
                                " (< loop.period_s).", gt=0)
    write_timeout_s: float = key(0.002, "Longest wait to send a command frame, s"
                                 " (< loop.period_s).", gt=0)
    rig_watchdog_s: float = key(0.05, "Rig-side watchdog, s: the rig drives the coil to its"
                                " safe value when no valid command arrives within this time"
                                " (> loop.period_s).", gt=0)


@dataclass(frozen=True, slots=True)
class CanConfig:
    """Options of the CAN-bus rig (backend "can")."""

    interface: str = key("socketcan", "python-can interface name (socketcan on a Linux rig).",
                         check=_nonempty)
    channel: str = key("can0", "python-can channel, e.g. can0.", check=_nonempty)
    bitrate: int = key(500000, "Bus bit rate, bit/s.", gt=0)
    node_id: int = key(1, "The rig's node id on the bus (it sets the frame ids).", ge=1, le=127)
    read_timeout_s: float = key(0.002, "Longest wait for a sample frame in one read, s"
                                " (< loop.period_s).", gt=0)
    rig_watchdog_s: float = key(0.05, "Rig-side watchdog, s: the rig drives the coil to its"
                                " safe value when no valid command arrives within this time"
                                " (> loop.period_s).", gt=0)


@dataclass(frozen=True, slots=True)
class DaqConfig:
    """Options of a DAQ card driven through Comedi (backend "daq")."""

    device: str = key("/dev/comedi0", "Comedi device file of the card.", check=_nonempty)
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


@dataclass(frozen=True, slots=True)
class HalConfig:
    """The device: which backend, and the options of each (only the chosen one is used)."""

    backend: str = key("sim", "Device backend: the simulated rig, or a real rig over a serial"
                       " line, CAN, or a DAQ card. Its options are in [hal.<backend>].",
                       choices=BACKENDS)
    sim: SimConfig = field(default_factory=SimConfig, metadata=_doc(
        "Simulated rig: nonlinear plant (eq. 3), driver, sensor noise."))
    serial: SerialConfig = field(default_factory=SerialConfig, metadata=_doc(
        "Real rig over a serial line."))
    can: CanConfig = field(default_factory=CanConfig, metadata=_doc("Real rig over CAN."))
    daq: DaqConfig = field(default_factory=DaqConfig, metadata=_doc(
        "Real rig through a DAQ card (Comedi)."))


@dataclass(frozen=True, slots=True)
class ControllerConfig:
    """The MPC controller (paper, section 3)."""

    model: str = key("paper", "Prediction model: eq. (18) as printed (exists only for"
                     " y_bar_v = 0 and a 5 ms period), or derived from [rig] for any y_bar_v"
                     " and period.", choices=MODEL_CHOICES)
    y_bar_v: float = key(0.0, "Operating point of the linearisation (sensor voltage), V.")
    prediction_horizon: int = key(20, "Prediction horizon N, samples.", ge=1)
    control_horizon: int = key(4, "Control horizon M, samples (<= N; no moves after M).", ge=1)
    rho: float = key(1.0, "Weight rho of the squared moves du^2 against the squared tracking"
                     " error in the cost, dimensionless.", gt=0)
    eta: float = key(0.0, "Weight eta of the integrated tracking error (integral action,"
                     " eqs. 14-17), dimensionless; 0 disables integral action.", ge=0)
    rate_constraint: bool = key(True, "Put the driver's rate limit into the QP:"
                                " |du| <= rig.slew_v_per_s * loop.period_s (section 5.2).")
    input_constraint: bool = key(True, "Put the saturation [rig.u_min_v, rig.u_max_v] into"
                                 " the QP.")
    output_constraint: str = key("soft", "Predicted-output limits [y_min_v, y_max_v] in the QP:"
                                 " soft (exact penalty on a slack, never infeasible), hard, or"
                                 " off.", choices=("soft", "hard", "off"))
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


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """The state estimate x_hat = [y, dy/dt] the controller starts from."""

    kind: str = key("derivative", "The paper's numerical derivative of y, a Kalman filter"
                    " on the linear model, or (simulated rig only) \"oracle\": the simulated"
                    " plant's true, noise-free [y, dy/dt], as the paper's sections 5.1-5.3"
                    " assume.", choices=("derivative", "kalman", "oracle"))
    measurement_std_v: float = key(0.01, "Kalman: standard deviation of the sensor noise, V.",
                                   gt=0)
    process_std_v_per_s2: float = key(50.0, "Kalman: standard deviation of the process noise"
                                      " on the acceleration, V/s^2.", gt=0)
    disturbance: bool = key(False, "Kalman: also estimate a constant input disturbance"
                            " (offset-free tracking); needs kind = \"kalman\".")
    disturbance_std_v: float = key(0.001, "Kalman: random-walk standard deviation of the"
                                   " disturbance per sample, V.", gt=0)


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """The fixed-rate loop and the real-time knobs (each warns once when not permitted)."""

    period_s: float = key(0.005, "Control period T, s (5 ms in the paper).", gt=0, lt=1)
    wake: str = key("sleep-spin", "How the loop waits for its next period: sleep to the"
                    " deadline, or sleep to spin_s before it and then busy-wait (less"
                    " lateness, one busy core).", choices=("sleep", "sleep-spin"))
    spin_s: float = key(0.0002, "Busy-wait before each deadline with wake = \"sleep-spin\","
                        " s (< period_s).", ge=0)
    timer_slack_ns: int = key(1, "Timer slack of the control thread (PR_SET_TIMERSLACK), ns;"
                              " 0 leaves the system default.", ge=0)
    sched_fifo: bool = key(False, "Run the control thread under SCHED_FIFO (needs"
                           " CAP_SYS_NICE).")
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
    landing_timeout_s: float = key(2.0, "Longest landing, s; then the ramp starts anyway.",
                                   gt=0)
    landing_rate_v_per_s: float = key(1.0, "How fast the reference moves to landing_y_v while"
                                      " landing, V/s.", gt=0)
    sensor_min_v: float = key(-10.0, "Lowest valid sensor reading, V; below it (or NaN) a"
                              " sample is bad.")
    sensor_max_v: float = key(10.0, "Highest valid sensor reading, V.")
    start_timeout_s: float = key(1.0, "Longest wait in the starting state for a valid sample"
                                 " inside the envelope before a fault, s.", gt=0)


@dataclass(frozen=True, slots=True)
class ReferenceStep:
    """One step of the reference profile."""

    t_s: float = key(0.0, "Start of the step, s since the start of the run.", ge=0,
                     required=True)
    r_v: float = key(0.0, "Reference sensor voltage from t_s on, V.", required=True)


_DEFAULT_PROFILE = (ReferenceStep(0.0, 0.0), ReferenceStep(1.0, 0.2),
                    ReferenceStep(4.0, -0.2), ReferenceStep(7.0, 0.0))


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """The reference r: a profile of steps in time (`maglev-rt ctl setpoint` overrides it)."""

    profile: tuple[ReferenceStep, ...] = key(
        _DEFAULT_PROFILE, "Steps of the reference: from t_s on the reference is r_v. The first"
        " step starts at t_s = 0, t_s strictly increasing.", check=_steps)
    repeat: bool = key(False, "Repeat the profile; a cycle ends at the last step's t_s (the"
                       " last step marks the end and takes the place of the first).")


@dataclass(frozen=True, slots=True)
class ControlConfig:
    """The control socket of `maglev-rt ctl` (status, setpoint, stop)."""

    socket_path: str = key("/tmp/maglev-rt.sock", "UNIX-domain socket path (mode 0600, removed"
                           " on exit); a relative path is relative to the working directory.",
                           check=_socket_path)


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    """Telemetry: a preallocated ring drained by a writer thread to Rerun."""

    enabled: bool = key(True, "Telemetry at all (false: no recording and no live view).")
    record: bool = key(True, "Write a Rerun recording (.rrd) of the run into record_dir.")
    record_dir: str = key("runs", "Directory of the recordings (relative to the working"
                          " directory).", check=_nonempty)
    grpc: bool = key(True, "Serve the live view over Rerun's gRPC at bind_ip:grpc_port.")
    grpc_port: int = key(9876, "TCP port of the live view.", ge=1, le=65535)
    bind_ip: str = key("127.0.0.1", "Address the live view binds to (loopback only).",
                       check=_loopback)
    connect_url: str = key("", "Also stream to a viewer already running at this URL, e.g."
                           " rerun+http://127.0.0.1:9876/proxy (\"\": none).", check=_rerun_url)
    ring_capacity: int = key(4096, "Rows of the telemetry ring (one row per cycle).", ge=1)
    drain_interval_s: float = key(0.05, "How often the writer thread drains the ring, s.", gt=0)


@dataclass(frozen=True, slots=True)
class Config:
    """The whole configuration; ``Config()`` is the default (the shipped config.toml)."""

    rig: RigConfig = field(default_factory=RigConfig, metadata=_doc(
        "The rig's physical parameters (paper, section 2) and the driver's limits."))
    hal: HalConfig = field(default_factory=HalConfig, metadata=_doc(
        "Hardware abstraction: which device, and its options."))
    controller: ControllerConfig = field(default_factory=ControllerConfig, metadata=_doc(
        "MPC controller (section 3); the paper's tuning N = 20, M = 4, rho = 1."))
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig, metadata=_doc(
        "State estimate [y, dy/dt]."))
    loop: LoopConfig = field(default_factory=LoopConfig, metadata=_doc(
        "Fixed-rate loop and real-time knobs."))
    deadline: DeadlineConfig = field(default_factory=DeadlineConfig, metadata=_doc(
        "Deadline monitor."))
    safety: SafetyConfig = field(default_factory=SafetyConfig, metadata=_doc(
        "Safety supervisor: fault limits and the safe state."))
    reference: ReferenceConfig = field(default_factory=ReferenceConfig, metadata=_doc(
        "Reference profile."))
    control: ControlConfig = field(default_factory=ControlConfig, metadata=_doc(
        "Control socket of `maglev-rt ctl`."))
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig, metadata=_doc(
        "Telemetry (Rerun)."))


# --------------------------------------------------------------------------- parsing

_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _is_schema(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _item_type(tp: Any) -> Any:
    """``X`` for ``tuple[X, ...]``, else ``None``."""
    if typing.get_origin(tp) is tuple:
        return typing.get_args(tp)[0]
    return None


_TYPE_NOUN = {bool: "a boolean (true or false)", int: "an integer", float: "a number",
              str: "a string"}
_TYPE_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def _noun(tp: Any) -> str:
    item = _item_type(tp)
    if item is not None:
        return "an array of tables" if _is_schema(item) else f"an array of {_TYPE_PLURAL[item]}"
    return "a table" if _is_schema(tp) else _TYPE_NOUN[tp]


def _got(raw: Any) -> str:
    if isinstance(raw, bool):
        return "a boolean"
    for t, noun in ((int, "an integer"), (float, "a float"), (str, "a string"),
                    (list, "an array"), (tuple, "an array"), (dict, "a table")):
        if isinstance(raw, t):
            return noun
    return "a date/time" if hasattr(raw, "isoformat") else type(raw).__name__


def _type_problem(tp: Any, raw: Any, path: str) -> ConfigProblem:
    expected = _noun(tp)
    hint = ""
    if isinstance(raw, str) and tp in (int, float):
        try:
            float(raw)
            hint = " (remove the quotes)"
        except ValueError:
            pass
    elif isinstance(raw, float) and tp is int and raw.is_integer():
        hint = f" (write {int(raw)})"
    elif isinstance(raw, str) and tp is bool and raw.lower() in ("true", "false"):
        hint = f" (write {raw.lower()} without quotes)"
    return _problem(path, raw, expected, f"expected {expected}, got {_got(raw)}{hint}")


def _close(word: str, candidates: list[str]) -> list[str]:
    """Near misses of ``word``: whole-name matches, else matches of a name's words.

    ``horizn`` is far from ``prediction_horizon`` as a whole but close to its last word, so
    both ``prediction_horizon`` and ``control_horizon`` are suggested.
    """
    lower = {c.lower(): c for c in candidates}
    hits = difflib.get_close_matches(word.lower(), list(lower), n=3, cutoff=0.6)
    if hits:
        return [lower[h] for h in hits]
    scored = []
    for c in candidates:
        words = c.lower().split("_")
        parts = ["_".join(words[i:j]) for i in range(len(words))
                 for j in range(i + 1, len(words) + 1)]
        parts = [p for p in parts if len(p) >= 3] or [c.lower()]
        score = max(difflib.SequenceMatcher(None, word.lower(), p).ratio() for p in parts)
        if score >= 0.8:
            scored.append((-score, c))
    return [c for _, c in sorted(scored)[:3]]


def _or_list(names: list[str], quote: str = "`") -> str:
    q = [f"{quote}{n}{quote}" for n in names]
    return q[0] if len(q) == 1 else ", ".join(q[:-1]) + " or " + q[-1]


def _leaf_paths(cls: type, prefix: str = "") -> Iterator[str]:
    for f in dataclasses.fields(cls):
        tp = _hints(cls)[f.name]
        path = f"{prefix}{f.name}"
        if _is_schema(tp):
            yield from _leaf_paths(tp, path + ".")
        else:
            yield path


def _unknown(name: str, raw: Any, path: str, cls: type, prefix: str) -> ConfigProblem:
    known = [f.name for f in dataclasses.fields(cls)]
    where = f"[{prefix}]" if prefix else "the top level"
    near = _close(name, known)
    if near:
        return _problem(path, raw, f"a key of {where}",
                        f"unknown key `{path}`; did you mean {_or_list(near)}?")
    elsewhere = [p for p in _leaf_paths(Config) if p.rsplit(".", 1)[-1] == name]
    elsewhere += [p for p in _section_paths(Config) if p.rsplit(".", 1)[-1] == name]
    if elsewhere:
        return _problem(path, raw, f"a key of {where}",
                        f"unknown key `{path}`; it belongs elsewhere: {_or_list(elsewhere)}")
    return _problem(path, raw, f"a key of {where}",
                    f"unknown key `{path}`; the keys of {where} are {', '.join(known)}")


def _section_paths(cls: type, prefix: str = "") -> Iterator[str]:
    for f in dataclasses.fields(cls):
        tp = _hints(cls)[f.name]
        if _is_schema(tp):
            yield f"{prefix}{f.name}"
            yield from _section_paths(tp, f"{prefix}{f.name}.")


def _parse_table(cls: type, raw: Any, prefix: str, out: list[ConfigProblem]) -> Any:
    """Build ``cls`` from the TOML table ``raw``; problems go to ``out``, bad keys default."""
    if not isinstance(raw, dict):
        out.append(_problem(prefix, raw, "a table", f"expected a table, got {_got(raw)}"))
        return cls()
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        path = f"{prefix}.{name}" if prefix else name
        if name not in fields:
            out.append(_unknown(name, value, path, cls, prefix))
            continue
        parsed = _parse_value(hints[name], value, path, _spec(fields[name]), out)
        if parsed is not _BAD:
            kwargs[name] = parsed
    for name, f in fields.items():
        if _spec(f).required and name not in raw:
            path = f"{prefix}.{name}"
            doc = _spec(f).doc.rstrip(".")
            out.append(_problem(path, None, _noun(hints[name]), f"missing key ({doc})"))
    return cls(**kwargs)


def _parse_value(tp: Any, raw: Any, path: str, spec: KeySpec, out: list[ConfigProblem]) -> Any:
    if _is_schema(tp):
        return _parse_table(tp, raw, path, out)
    item = _item_type(tp)
    if item is not None:
        if not isinstance(raw, (list, tuple)):
            out.append(_type_problem(tp, raw, path))
            return _BAD
        n_before = len(out)
        if _is_schema(item):
            items = [_parse_table(item, r, f"{path}[{i}]", out) for i, r in enumerate(raw)]
        else:
            items = [_parse_scalar(item, r, f"{path}[{i}]", spec, out) for i, r in enumerate(raw)]
        if len(out) > n_before:
            return _BAD
        value: Any = tuple(items)
    else:
        value = _parse_scalar(tp, raw, path, spec, out)
        if value is _BAD:
            return _BAD
    if spec.check is not None:
        expected = spec.check(value)
        if expected is not None:
            out.append(_problem(path, raw, expected))
            return _BAD
    return value


def _in_bounds(v: float, s: KeySpec) -> bool:
    return not ((s.ge is not None and v < s.ge) or (s.gt is not None and v <= s.gt)
                or (s.le is not None and v > s.le) or (s.lt is not None and v >= s.lt))


def _parse_scalar(tp: Any, raw: Any, path: str, spec: KeySpec, out: list[ConfigProblem]) -> Any:
    number = isinstance(raw, (int, float)) and not isinstance(raw, bool)
    ok = {bool: isinstance(raw, bool), int: isinstance(raw, int) and not isinstance(raw, bool),
          float: number, str: isinstance(raw, str)}[tp]
    if not ok:
        out.append(_type_problem(tp, raw, path))
        return _BAD
    value = float(raw) if tp is float else raw
    if tp is float and not math.isfinite(value):
        out.append(_problem(path, raw, "a finite number"))
        return _BAD
    if spec.choices and value not in spec.choices:
        listed = ", ".join(f'"{c}"' for c in spec.choices)
        near = _close(str(value), list(spec.choices))
        hint = f"; did you mean {_or_list(near, quote=chr(34))}?" if near else ""
        out.append(_problem(path, raw, f"one of {listed}", f"must be one of {listed}{hint}"))
        return _BAD
    if tp in (int, float) and not _in_bounds(value, spec):
        out.append(_problem(path, raw, spec.bounds_text()))
        return _BAD
    return value


# --------------------------------------------------------------------------- cross-field rules

Rule = Callable[[Config], Iterator[ConfigProblem]]
_RULES: list[tuple[tuple[str, ...], Rule]] = []


def _rule(*reads: str) -> Callable[[Rule], Rule]:
    """Register a rule relating several keys; it runs only when every key it reads was valid."""
    def register(fn: Rule) -> Rule:
        _RULES.append((reads, fn))
        return fn
    return register


def _touches(path: str, reads: tuple[str, ...], items: bool = True) -> bool:
    """Whether a problem at ``path`` concerns a key the rule reads (or a key inside it).

    ``items=False`` ignores problems inside array elements: a rule's problem on one step's
    ``t_s`` does not stop the rule checking every step's ``r_v``, whereas a parse problem in
    a step leaves the whole array unusable.
    """
    prefixes = tuple(r + sep for r in reads for sep in (".", "[") if items or sep == ".")
    if path in reads or path.startswith(prefixes):
        return True
    # a whole table that was not a table (``controller = 3``) covers every key in it
    return any(r.startswith((path + ".", path + "[")) for r in reads)


@_rule("controller.control_horizon", "controller.prediction_horizon")
def _horizons(c: Config) -> Iterator[ConfigProblem]:
    k = c.controller
    if k.control_horizon > k.prediction_horizon:
        yield _problem("controller.control_horizon", k.control_horizon,
                       f"<= controller.prediction_horizon ({k.prediction_horizon})")


def _ordered(lo_path: str, lo: float, hi_path: str, hi: float) -> Iterator[ConfigProblem]:
    if not lo < hi:
        yield _problem(lo_path, lo, f"< {hi_path} ({_show(hi)})")


@_rule("rig.u_min_v", "rig.u_max_v")
def _u_limits(c: Config) -> Iterator[ConfigProblem]:
    yield from _ordered("rig.u_min_v", c.rig.u_min_v, "rig.u_max_v", c.rig.u_max_v)


@_rule("controller.y_min_v", "controller.y_max_v")
def _y_limits(c: Config) -> Iterator[ConfigProblem]:
    k = c.controller
    yield from _ordered("controller.y_min_v", k.y_min_v, "controller.y_max_v", k.y_max_v)


@_rule("safety.sensor_min_v", "safety.sensor_max_v")
def _safety_sensor_range(c: Config) -> Iterator[ConfigProblem]:
    k = c.safety
    yield from _ordered("safety.sensor_min_v", k.sensor_min_v, "safety.sensor_max_v",
                        k.sensor_max_v)


@_rule("estimator.kind", "hal.backend")
def _oracle_needs_sim(c: Config) -> Iterator[ConfigProblem]:
    if c.estimator.kind == "oracle" and c.hal.backend != "sim":
        yield _problem("estimator.kind", "oracle", "\"derivative\" or \"kalman\" with a real"
                       " rig (the oracle reads the simulated plant's true state)")


@_rule("safety.y_min_v", "safety.y_max_v")
def _envelope(c: Config) -> Iterator[ConfigProblem]:
    s = c.safety
    yield from _ordered("safety.y_min_v", s.y_min_v, "safety.y_max_v", s.y_max_v)


@_rule("hal.sim.sensor_min_v", "hal.sim.sensor_max_v")
def _sensor_range(c: Config) -> Iterator[ConfigProblem]:
    s = c.hal.sim
    yield from _ordered("hal.sim.sensor_min_v", s.sensor_min_v,
                        "hal.sim.sensor_max_v", s.sensor_max_v)


@_rule("hal.daq.ao_min_v", "hal.daq.ao_max_v")
def _ao_range(c: Config) -> Iterator[ConfigProblem]:
    d = c.hal.daq
    yield from _ordered("hal.daq.ao_min_v", d.ao_min_v, "hal.daq.ao_max_v", d.ao_max_v)


def _inside(path: str, v: float, lo: float, hi: float, what: str) -> Iterator[ConfigProblem]:
    if not lo <= v <= hi:
        yield _problem(path, v, f"within {what} [{_show(lo)}, {_show(hi)}]")


def _ylim(c: Config) -> tuple[float, float, str]:
    k = c.controller
    return k.y_min_v, k.y_max_v, "the controller's output limits controller.y_min_v..y_max_v"


def _env(c: Config) -> tuple[float, float, str]:
    s = c.safety
    return s.y_min_v, s.y_max_v, "the safety envelope safety.y_min_v..y_max_v"


@_rule("reference.profile")
def _profile_times(c: Config) -> Iterator[ConfigProblem]:
    steps = c.reference.profile
    if steps[0].t_s != 0.0:
        yield _problem("reference.profile[0].t_s", steps[0].t_s, "0",
                       "must be 0 (the reference must be defined from the start)")
    for i in range(1, len(steps)):
        if steps[i].t_s <= steps[i - 1].t_s:
            yield _problem(f"reference.profile[{i}].t_s", steps[i].t_s,
                           f"> reference.profile[{i - 1}].t_s ({_show(steps[i - 1].t_s)})",
                           f"must be > reference.profile[{i - 1}].t_s ({_show(steps[i - 1].t_s)})"
                           " (steps strictly increasing in time)")


@_rule("reference.profile", "reference.repeat")
def _profile_repeat(c: Config) -> Iterator[ConfigProblem]:
    if c.reference.repeat and len(c.reference.profile) < 2:
        yield _problem("reference.repeat", True, "false with a single step",
                       "a repeated profile needs at least two steps (the last one ends the"
                       " cycle)")


@_rule("reference.profile", "controller.y_min_v", "controller.y_max_v")
def _profile_in_limits(c: Config) -> Iterator[ConfigProblem]:
    for i, s in enumerate(c.reference.profile):
        yield from _inside(f"reference.profile[{i}].r_v", s.r_v, *_ylim(c))


@_rule("reference.profile", "safety.y_min_v", "safety.y_max_v")
def _profile_in_envelope(c: Config) -> Iterator[ConfigProblem]:
    for i, s in enumerate(c.reference.profile):
        yield from _inside(f"reference.profile[{i}].r_v", s.r_v, *_env(c))


@_rule("controller.model", "controller.y_bar_v", "loop.period_s")
def _paper_model(c: Config) -> Iterator[ConfigProblem]:
    if c.controller.model != "paper":
        return
    why = ("with model = \"paper\" (eq. 18 exists only at y_bar = 0 V and T = 5 ms);"
           " for anything else use model = \"derived\"")
    if abs(c.controller.y_bar_v - PAPER_Y_BAR_V) > 1e-12:
        yield _problem("controller.y_bar_v", c.controller.y_bar_v, _show(PAPER_Y_BAR_V),
                       f"must be {_show(PAPER_Y_BAR_V)} {why}")
    if abs(c.loop.period_s - PAPER_PERIOD_S) > 1e-12:
        yield _problem("loop.period_s", c.loop.period_s, _show(PAPER_PERIOD_S),
                       f"must be {_show(PAPER_PERIOD_S)} {why}")


@_rule("controller.y_bar_v", "controller.y_min_v", "controller.y_max_v", "rig")
def _operating_point(c: Config) -> Iterator[ConfigProblem]:
    y_bar, rig = c.controller.y_bar_v, c.rig
    if y_bar <= rig.y0_v:
        yield _problem("controller.y_bar_v", y_bar, f"> rig.y0_v ({_show(rig.y0_v)})",
                       f"must be > rig.y0_v ({_show(rig.y0_v)}), the reading at zero gap")
        return
    yield from _inside("controller.y_bar_v", y_bar, *_ylim(c))
    u_bar = equilibrium_u_v(rig.plant_params(), y_bar)
    if not rig.u_min_v <= u_bar <= rig.u_max_v:
        yield _problem("controller.y_bar_v", y_bar, "a position the driver can hold",
                       f"needs u = {u_bar:.3g} V to hold the sphere (eq. 4), outside"
                       f" [rig.u_min_v, rig.u_max_v] = [{_show(rig.u_min_v)},"
                       f" {_show(rig.u_max_v)}]")


@_rule("safety.safe_u_v", "rig.u_min_v", "rig.u_max_v")
def _safe_u(c: Config) -> Iterator[ConfigProblem]:
    yield from _inside("safety.safe_u_v", c.safety.safe_u_v, c.rig.u_min_v, c.rig.u_max_v,
                       "the driver's range rig.u_min_v..u_max_v")


@_rule("safety.landing_y_v", "safety.y_min_v", "safety.y_max_v")
def _landing_in_envelope(c: Config) -> Iterator[ConfigProblem]:
    yield from _inside("safety.landing_y_v", c.safety.landing_y_v, *_env(c))


@_rule("safety.landing_y_v", "controller.y_min_v", "controller.y_max_v")
def _landing_in_limits(c: Config) -> Iterator[ConfigProblem]:
    yield from _inside("safety.landing_y_v", c.safety.landing_y_v, *_ylim(c))


@_rule("hal.sim.floor_y_v", "hal.sim.initial_y_v", "rig.y0_v")
def _sim_positions(c: Config) -> Iterator[ConfigProblem]:
    s, y0 = c.hal.sim, c.rig.y0_v
    if s.floor_y_v <= y0:
        yield _problem("hal.sim.floor_y_v", s.floor_y_v, f"> rig.y0_v ({_show(y0)})")
    elif not y0 < s.initial_y_v <= s.floor_y_v:
        yield _problem("hal.sim.initial_y_v", s.initial_y_v,
                       f"> rig.y0_v ({_show(y0)}) and <= hal.sim.floor_y_v"
                       f" ({_show(s.floor_y_v)})")


@_rule("loop.spin_s", "loop.period_s")
def _spin(c: Config) -> Iterator[ConfigProblem]:
    if c.loop.spin_s >= c.loop.period_s:
        yield _problem("loop.spin_s", c.loop.spin_s, f"< loop.period_s ({_show(c.loop.period_s)})")


@_rule("deadline.qp_budget_fraction", "deadline.compute_budget_fraction")
def _budgets(c: Config) -> Iterator[ConfigProblem]:
    d = c.deadline
    if d.qp_budget_fraction > d.compute_budget_fraction:
        yield _problem("deadline.qp_budget_fraction", d.qp_budget_fraction,
                       f"<= deadline.compute_budget_fraction ({_show(d.compute_budget_fraction)})")


@_rule("safety.stale_timeout_s", "loop.period_s")
def _stale(c: Config) -> Iterator[ConfigProblem]:
    if c.safety.stale_timeout_s <= c.loop.period_s:
        yield _problem("safety.stale_timeout_s", c.safety.stale_timeout_s,
                       f"> loop.period_s ({_show(c.loop.period_s)})")


@_rule("hal.backend", "hal.serial", "hal.can", "loop.period_s")
def _link_timing(c: Config) -> Iterator[ConfigProblem]:
    """Only the chosen backend's timeouts are held against the period."""
    if c.hal.backend not in ("serial", "can"):
        return
    opts = c.hal.serial if c.hal.backend == "serial" else c.hal.can
    prefix, period = f"hal.{c.hal.backend}", c.loop.period_s
    for name in ("read_timeout_s", "write_timeout_s"):
        v = getattr(opts, name, None)
        if v is not None and v >= period:
            yield _problem(f"{prefix}.{name}", v, f"< loop.period_s ({_show(period)})")
    if opts.rig_watchdog_s <= period:
        yield _problem(f"{prefix}.rig_watchdog_s", opts.rig_watchdog_s,
                       f"> loop.period_s ({_show(period)})")


@_rule("hal.backend", "hal.daq", "rig.u_min_v", "rig.u_max_v")
def _daq_span(c: Config) -> Iterator[ConfigProblem]:
    d, rig = c.hal.daq, c.rig
    if c.hal.backend != "daq":
        return
    lo, hi = rig.u_min_v + d.ao_offset_v, rig.u_max_v + d.ao_offset_v
    if lo < d.ao_min_v or hi > d.ao_max_v:
        yield _problem("hal.daq.ao_offset_v", d.ao_offset_v,
                       "an offset that maps [rig.u_min_v, rig.u_max_v] into"
                       " [hal.daq.ao_min_v, hal.daq.ao_max_v]",
                       f"maps [rig.u_min_v, rig.u_max_v] to [{_show(lo)}, {_show(hi)}] V,"
                       f" outside the card's [{_show(d.ao_min_v)}, {_show(d.ao_max_v)}] V")


@_rule("estimator.disturbance", "estimator.kind")
def _disturbance(c: Config) -> Iterator[ConfigProblem]:
    if c.estimator.disturbance and c.estimator.kind != "kalman":
        yield _problem("estimator.disturbance", True, "false with kind = \"derivative\"",
                       "needs estimator.kind = \"kalman\" (the derivative estimator has no"
                       " disturbance state)")


@_rule("telemetry.ring_capacity", "telemetry.drain_interval_s", "loop.period_s")
def _ring(c: Config) -> Iterator[ConfigProblem]:
    t = c.telemetry
    need = 2 * math.ceil(t.drain_interval_s / c.loop.period_s)
    if t.ring_capacity < need:
        yield _problem("telemetry.ring_capacity", t.ring_capacity, f">= {need}",
                       f"must be >= {need} (two drain intervals of rows, so none is lost)")


def _cross_checks(cfg: Config, found: list[ConfigProblem]) -> None:
    """Run the rules in order, appending to ``found``; a rule is skipped when a key it reads
    already has a problem (also one found by an earlier rule: inverted limits are reported
    once, not again by every rule that uses them)."""
    parsed = len(found)
    for reads, fn in _RULES:
        if not any(_touches(p.path, reads, i < parsed) for i, p in enumerate(found)):
            found.extend(fn(cfg))


# --------------------------------------------------------------------------- public API


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document and build the :class:`Config`.

    Parameters
    ----------
    data : the document as ``tomllib`` returns it (an empty dict gives the defaults).
    source : name used in the messages (the file name).

    Raises
    ------
    ConfigError
        With every problem found, when there is at least one.
    """
    problems: list[ConfigProblem] = []
    cfg = _parse_table(Config, data, "", problems)
    _cross_checks(cfg, problems)
    if problems:
        raise ConfigError(problems, source)
    return typing.cast(Config, cfg)


def load_config(path: str | Path | None = None) -> Config:
    """Read and validate a TOML file; ``None`` gives the defaults.

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid TOML (line and column in the message), or
        fails validation.
    """
    if path is None:
        return Config()
    source = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError([_problem("", source, "a readable file",
                                    f"cannot read the file: {e.strerror or e}")], source) from e
    except UnicodeDecodeError as e:
        raise ConfigError([_problem("", source, "UTF-8 text",
                                    f"not UTF-8 text (byte {e.start})")], source) from e
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = re.search(r"\(at line (\d+), column (\d+)\)$", msg)
        if m:
            msg = f"line {m[1]}, column {m[2]}: invalid TOML: {msg[:m.start()].strip()}"
        else:
            msg = f"invalid TOML: {msg}"
        raise ConfigError([_problem("", None, "valid TOML", msg)], source) from e
    return parse_config(data, source)


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The configuration as plain TOML-ready values (tables as dicts, arrays as lists)."""
    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v
    return typing.cast(dict[str, Any], plain(cfg))


def config_to_toml(cfg: Config, comments: bool = False) -> str:
    """The configuration as TOML that :func:`load_config` reads back to an equal object.

    With ``comments`` every section and key is preceded by its documentation (this is how
    the shipped ``config.toml`` was written).
    """
    lines: list[str] = []
    _emit(cfg, "", lines, comments, None)
    return "\n".join(lines).strip("\n") + "\n"


def format_effective(cfg: Config, source: str | None = None) -> str:
    """The effective configuration for ``check-config``: TOML, every key, non-defaults marked.

    A key whose value differs from the default ends in ``# default: <value>``. The output
    parses back (:func:`parse_config`) to an equal :class:`Config`.
    """
    head = [f"# Effective configuration{f' from {source}' if source else ''}; keys not set"
            " there have their defaults.", "# A changed value is marked `# default: ...`.", ""]
    lines: list[str] = []
    _emit(cfg, "", lines, False, Config())
    return "\n".join(head + lines).strip("\n") + "\n"


# --------------------------------------------------------------------------- TOML writing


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


def _show(v: Any) -> str:
    """A value as TOML would write it (``true``, ``"sim"``, ``[1, 2]``), at most 60 chars."""
    if isinstance(v, bool):
        s = "true" if v else "false"
    elif isinstance(v, (int, float)):
        s = repr(v)
    elif isinstance(v, str):
        s = _toml_str(v)
    elif isinstance(v, (list, tuple)):
        s = "[" + ", ".join(_show(x) for x in v) + "]"
    elif isinstance(v, dict):
        s = "{" + ", ".join(f"{k} = {_show(x)}" for k, x in v.items()) + "}"
    elif dataclasses.is_dataclass(v) and not isinstance(v, type):
        s = _show(config_to_dict(v))
    elif v is None:
        s = "(missing)"
    else:
        s = str(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _literal(v: Any) -> str:
    if isinstance(v, tuple) and not v:
        return "[]"
    if isinstance(v, tuple):
        return "[" + ", ".join(_literal(x) for x in v) + "]"
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, float):
        return repr(v)  # repr round-trips, and TOML reads inf/nan/1e-05 alike
    return _show(v)


def _doc_lines(spec: KeySpec, tp: Any) -> list[str]:
    text = spec.doc
    if spec.choices:
        text += " One of: " + " | ".join(f'"{c}"' for c in spec.choices) + "."
    bounds = spec.bounds_text().replace(" ", "\0")  # keep "<= 1" on one line
    if bounds:
        text += f" {'Each entry must' if _item_type(tp) else 'Must'} be {bounds}."
    return ["# " + line.replace("\0", " ") for line in textwrap.wrap(text, 96)]


def _emit(obj: Any, path: str, lines: list[str], comments: bool, default: Any) -> None:
    """Write ``obj`` (a table) at ``path``: its scalars, then arrays of tables, then tables."""
    cls = type(obj)
    hints = _hints(cls)
    fs = dataclasses.fields(cls)
    tables = [f for f in fs if _is_schema(hints[f.name])]
    arrays = [f for f in fs if _is_schema(_item_type(hints[f.name]))
              and getattr(obj, f.name)]
    scalars = [f for f in fs if f not in tables and f not in arrays]
    for f in scalars:
        v = getattr(obj, f.name)
        if comments:
            lines.extend(_doc_lines(_spec(f), hints[f.name]))
        mark = ""
        if default is not None and v != getattr(default, f.name):
            mark = f"  # default: {_literal(getattr(default, f.name))}"
        lines.append(f"{f.name} = {_literal(v)}{mark}")
    for f in arrays:
        items = getattr(obj, f.name)
        lines.append("")
        if comments:
            lines.extend(_doc_lines(_spec(f), hints[f.name]))
        if default is not None and items != getattr(default, f.name):
            lines.append("# changed from the default profile")
        for i, item in enumerate(items):
            lines.extend([""] if i else [])
            lines.append(f"[[{path}.{f.name}]]")
            _emit(item, "", lines, comments and i == 0, None)
    for f in tables:
        sub = f"{path}.{f.name}" if path else f.name
        lines.append("")
        if comments:
            lines.extend(_doc_lines(_spec(f), hints[f.name]))
        lines.append(f"[{sub}]")
        _emit(getattr(obj, f.name), sub, lines, comments,
              None if default is None else getattr(default, f.name))


def with_overrides(cfg: Config, changes: dict[str, Any], source: str = "<overrides>") -> Config:
    """A copy of ``cfg`` with dotted keys changed, validated like a file.

    ``with_overrides(cfg, {"controller.prediction_horizon": 10})``; array values (the
    reference profile) are given as lists of dicts. Raises :class:`ConfigError`.
    """
    data = config_to_dict(cfg)
    for dotted, value in changes.items():
        *parents, leaf = dotted.split(".")
        node = data
        for p in parents:
            node = node[p]
        if leaf not in node:
            raise ConfigError([_problem(dotted, value, "an existing key",
                                        f"unknown key `{dotted}`")], source)
        node[leaf] = value
    return parse_config(data, source)
