"""Tests of maglev_rt.config: defaults, the shipped file, every kind of bad config, printing."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from maglev_rt.config import (
    Config,
    ConfigError,
    ConfigProblem,
    ConfigWarning,
    config_to_dict,
    config_to_toml,
    format_effective,
    load_config,
    parse_config,
)
from maglev_rt.control.plant import PlantParams

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "config.toml"


def problems_of(text: str) -> list[ConfigProblem]:
    with pytest.raises(ConfigError) as info:
        parse_config(tomllib.loads(text), "config.toml")
    return info.value.problems


def lines_of(text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        parse_config(tomllib.loads(text), "config.toml")
    return str(info.value).splitlines()


def leaf_paths(d: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += leaf_paths(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out


# ----------------------------------------------------------------- defaults and the shipped file


def test_empty_file_and_none_are_the_defaults(tmp_path: Path) -> None:
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    assert load_config(empty) == Config()
    assert load_config(None) == Config()
    assert parse_config({}, "x") == Config()


def test_shipped_config_loads_and_equals_the_defaults() -> None:
    assert load_config(SHIPPED) == Config()


def test_shipped_config_states_and_comments_every_key() -> None:
    lines = SHIPPED.read_text().splitlines()
    data = tomllib.loads(SHIPPED.read_text())
    # every key of the schema is written out explicitly (the profile as an array of tables)
    written = leaf_paths({k: v for k, v in data.items()})
    expected = leaf_paths(config_to_dict(Config()))
    assert sorted(written) == sorted(expected)
    # and every `key = value` line in the file has a comment right above it (the steps of the
    # profile after the first one repeat the same two keys and are left uncommented)
    seen_in_profile = 0
    for i, line in enumerate(lines):
        if line.startswith("[[reference.profile]]"):
            seen_in_profile += 1
        if "=" in line and not line.startswith(("#", "[")):
            if seen_in_profile > 1:
                continue
            assert lines[i - 1].startswith("#") or lines[i - 2].startswith("#"), line


def test_defaults_are_the_papers_horizons_offset_free_and_the_rigs_limits() -> None:
    """The paper's N and M and model; rho = 8 and the Kalman filter with its disturbance
    state (issue 25, docs/robustness.md: the paper's rho = 1 is its own profile)."""
    c = Config()
    assert (c.controller.prediction_horizon, c.controller.control_horizon) == (20, 4)
    assert c.controller.rho == 8.0 and c.controller.model == "paper"
    assert c.estimator.kind == "kalman" and c.estimator.disturbance
    assert (c.rig.u_min_v, c.rig.u_max_v, c.rig.slew_v_per_s) == (-3.0, 5.0, 50.0)
    assert c.loop.period_s == 0.005 and c.hal.backend == "sim"
    assert [(s.t_s, s.r_v) for s in c.reference.profile] == [
        (0.0, 0.0), (1.0, 0.2), (4.0, -0.2), (7.0, 0.0)]
    assert c.rig.plant_params() == PlantParams()


def test_config_is_frozen_and_slotted() -> None:
    c = Config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.controller.rho = 2.0  # type: ignore[misc]
    assert not hasattr(c.controller, "__dict__")


def test_int_is_accepted_where_a_float_is_expected() -> None:
    c = parse_config(tomllib.loads("[controller]\nrho = 2\n"), "x")
    assert c.controller.rho == 2.0 and type(c.controller.rho) is float


def test_good_non_default_config() -> None:
    c = parse_config(tomllib.loads("""
        [controller]
        model = "derived"
        y_bar_v = 0.5
        [loop]
        period_s = 0.002
        spin_s = 0.0001
        cpu_affinity = [1, 3]
        [hal]
        backend = "serial"
        [hal.serial]
        port = "loop://"
        read_timeout_s = 0.001
        write_timeout_s = 0.001
        [reference]
        repeat = true
        profile = [{t_s = 0, r_v = 0.5}, {t_s = 2, r_v = 0.5}]
    """), "x")
    assert c.loop.cpu_affinity == (1, 3)
    assert c.hal.serial.port == "loop://"
    assert c.reference.profile[1].t_s == 2.0


def test_rules_of_backends_not_chosen_are_not_applied() -> None:
    # the serial timeout exceeds the period, but the serial backend is not used
    c = parse_config(tomllib.loads("[hal.serial]\nread_timeout_s = 0.01\n"), "x")
    assert c.hal.serial.read_timeout_s == 0.01
    probs = problems_of("[hal]\nbackend = 'serial'\n[hal.serial]\nread_timeout_s = 0.01\n")
    assert [p.path for p in probs] == ["hal.serial.read_timeout_s"]


# ----------------------------------------------------------------- bad configs, one at a time

BAD = [
    # (case, TOML, key path, text expected in the message)
    ("unknown key, suggestion", "[controller]\nhorizn = 20\n", "controller.horizn",
     "unknown key `controller.horizn`; did you mean `control_horizon` or `prediction_horizon`?"),
    ("unknown key, near miss", "[controller]\npredicton_horizon = 20\n",
     "controller.predicton_horizon", "did you mean `prediction_horizon`"),
    ("unknown section", "[controler]\nrho = 1\n", "controler", "did you mean `controller`"),
    ("key in the wrong section", "[loop]\nslew_v_per_s = 40\n", "loop.slew_v_per_s",
     "it belongs elsewhere: `rig.slew_v_per_s`"),
    ("unknown key, no near miss", "[deadline]\nxyz = 1\n", "deadline.xyz",
     "the keys of [deadline] are compute_budget_fraction, qp_budget_fraction,"),
    ("bool is not an int", "[controller]\nprediction_horizon = true\n",
     "controller.prediction_horizon", "expected an integer, got a boolean"),
    ("float is not an int", "[controller]\ncontrol_horizon = 4.0\n",
     "controller.control_horizon", "expected an integer, got a float (write 4)"),
    ("quoted number", "[controller]\nrho = \"1\"\n", "controller.rho",
     "expected a number, got a string (remove the quotes)"),
    ("string for a bool", "[controller]\nwarm_start = \"yes\"\n", "controller.warm_start",
     "expected a boolean (true or false), got a string"),
    ("table for a scalar", "[controller]\nrho = {a = 1}\n", "controller.rho",
     "expected a number, got a table"),
    ("scalar for a table", "controller = 3\n", "controller", "expected a table, got an integer"),
    ("not finite", "[rig]\nm_kg = nan\n", "rig.m_kg", "must be a finite number"),
    ("out of range", "[loop]\nfifo_priority = 0\n", "loop.fifo_priority",
     "must be >= 1 and <= 99"),
    ("out of range, float", "[loop]\nperiod_s = 1.5\n", "loop.period_s", "must be >= 0.0001 and < 1"),
    ("negative eta", "[controller]\neta = -1\n", "controller.eta", "must be >= 0"),
    ("zero rho", "[controller]\nrho = 0\n", "controller.rho", "must be > 0"),
    ("zero slew", "[rig]\nslew_v_per_s = 0\n", "rig.slew_v_per_s", "must be > 0"),
    ("port out of range", "[telemetry]\ngrpc_port = 70000\n", "telemetry.grpc_port",
     "must be >= 0 and <= 65535"),
    ("M > N", "[controller]\ncontrol_horizon = 10\nprediction_horizon = 8\n", "controller.control_horizon",
     "must be <= controller.prediction_horizon (8)"),
    ("N < 1", "[controller]\nprediction_horizon = 0\n", "controller.prediction_horizon",
     "must be >= 1"),
    ("inverted u limits", "[rig]\nu_min_v = 6\n", "rig.u_min_v", "must be < rig.u_max_v (5.0)"),
    ("inverted y limits", "[controller]\ny_min_v = 2\ny_max_v = -2\n", "controller.y_min_v",
     "must be < controller.y_max_v (-2.0)"),
    ("inverted envelope", "[safety]\ny_min_v = 1\ny_max_v = 0.5\n", "safety.y_min_v",
     "must be < safety.y_max_v (0.5)"),
    ("inverted sensor range", "[hal.sim]\nsensor_min_v = 10\nsensor_max_v = -10\n",
     "hal.sim.sensor_min_v", "must be < hal.sim.sensor_max_v (-10.0)"),
    ("reference outside the controller limits",
     "[controller]\ny_max_v = 0.1\n[safety]\nlanding_y_v = 0\n", "reference.profile[1].r_v",
     "must be within the controller's output limits controller.y_min_v..y_max_v [-2.0, 0.1]"),
    ("reference outside the envelope", "[safety]\ny_min_v = -0.1\nsetpoint_margin_v = 0.1\n",
     "reference.profile[2].r_v",
     "must be within the safety envelope less safety.setpoint_margin_v (0.1) [0.0, 1.9]"),
    ("reference within the setpoint margin", "[[reference.profile]]\nt_s = 0\nr_v = 1.7\n",
     "reference.profile[0].r_v",
     "must be within the safety envelope less safety.setpoint_margin_v (0.4) [-1.6, 1.6]"),
    ("reference times not increasing",
     "[[reference.profile]]\nt_s = 0\nr_v = 0\n[[reference.profile]]\nt_s = 0\nr_v = 0.1\n",
     "reference.profile[1].t_s", "must be > reference.profile[0].t_s (0.0)"),
    ("reference not from 0", "[[reference.profile]]\nt_s = 1\nr_v = 0\n",
     "reference.profile[0].t_s", "must be 0 (the reference must be defined from the start)"),
    ("reference negative time", "[[reference.profile]]\nt_s = -1\nr_v = 0\n",
     "reference.profile[0].t_s", "must be >= 0"),
    ("reference step missing a key", "[[reference.profile]]\nr_v = 0\n",
     "reference.profile[0].t_s", "missing key (Start of the step"),
    ("empty profile", "[reference]\nprofile = []\n", "reference.profile",
     "must be at least one [[reference.profile]] step"),
    ("repeat with one step", "[reference]\nrepeat = true\nprofile = [{t_s = 0, r_v = 0}]\n",
     "reference.repeat", "a repeated profile needs at least two steps"),
    ("unknown backend", "[hal]\nbackend = \"usb\"\n", "hal.backend",
     "must be one of \"sim\", \"serial\", \"can\", \"daq\""),
    ("backend near miss", "[hal]\nbackend = \"serail\"\n", "hal.backend",
     "did you mean \"serial\"?"),
    ("bad enum", "[controller]\noutput_constraint = \"sft\"\n", "controller.output_constraint",
     "must be one of \"soft\", \"hard\", \"off\"; did you mean \"soft\"?"),
    ("bad solver", "[controller]\nsolver = \"osqp\"\n", "controller.solver",
     "must be one of \"piqp\", \"daqp\""),
    ("non-loopback bind_ip", "[telemetry]\nbind_ip = \"0.0.0.0\"\n", "telemetry.bind_ip",
     "must be a loopback IP address such as \"127.0.0.1\" or \"::1\""),
    ("hostname bind_ip", "[telemetry]\nbind_ip = \"localhost\"\n", "telemetry.bind_ip",
     "must be a loopback IP address"),
    ("bad connect_url", "[telemetry]\nconnect_url = \"http://x\"\n", "telemetry.connect_url",
     "a Rerun URL such as \"rerun+http://127.0.0.1:9876/proxy\""),
    ("paper model, other period", "[loop]\nperiod_s = 0.002\n", "loop.period_s",
     "must be 0.005 with model = \"paper\" (eq. 18 exists only at y_bar = 0 V and T = 5 ms);"
     " for anything else use model = \"derived\""),
    ("paper model, other y_bar", "[controller]\ny_bar_v = 0.5\n", "controller.y_bar_v",
     "use model = \"derived\""),
    ("y_bar below y0", "[controller]\nmodel = \"derived\"\ny_bar_v = -8\n", "controller.y_bar_v",
     "must be > rig.y0_v (-7.47), the reading at zero gap"),
    ("y_bar the driver cannot hold", "[controller]\nmodel = \"derived\"\ny_bar_v = 1.9\n"
     "[rig]\nu_max_v = 2\n", "controller.y_bar_v", "needs u = 4.06 V to hold the sphere"),
    ("safe u outside the driver range", "[safety]\nsafe_u_v = -4\n", "safety.safe_u_v",
     "must be within the driver's range rig.u_min_v..u_max_v [-3.0, 5.0]"),
    ("landing outside the envelope", "[safety]\nlanding_y_v = 2.5\n", "safety.landing_y_v",
     "must be within the safety envelope"),
    ("spin not shorter than the period", "[loop]\nspin_s = 0.005\n", "loop.spin_s",
     "must be < loop.period_s (0.005)"),
    ("negative sleep slice", "[loop]\nsleep_slice_s = -0.0001\n", "loop.sleep_slice_s",
     "must be >= 0"),
    ("qp budget above compute budget", "[deadline]\nqp_budget_fraction = 0.7\n",
     "deadline.qp_budget_fraction", "must be <= deadline.compute_budget_fraction (0.6)"),
    ("zero miss streak", "[deadline]\nfault_after_misses = 0\n", "deadline.fault_after_misses",
     "must be >= 1"),
    ("stale timeout below the period", "[safety]\nstale_timeout_s = 0.001\n",
     "safety.stale_timeout_s", "must be > loop.period_s (0.005)"),
    ("floor below y0", "[hal.sim]\nfloor_y_v = -8\n", "hal.sim.floor_y_v",
     "must be > rig.y0_v (-7.47)"),
    ("start below the floor", "[hal.sim]\ninitial_y_v = 3\n", "hal.sim.initial_y_v",
     "must be > rig.y0_v (-7.47) and <= hal.sim.floor_y_v (2.5)"),
    ("repeated cpu", "[loop]\ncpu_affinity = [1, 1]\n", "loop.cpu_affinity",
     "must be a list without repeated entries"),
    ("negative cpu", "[loop]\ncpu_affinity = [-1]\n", "loop.cpu_affinity[0]", "must be >= 0"),
    ("cpu list of strings", "[loop]\ncpu_affinity = \"0\"\n", "loop.cpu_affinity",
     "expected an array of integers, got a string"),
    ("watchdog shorter than the period",
     "[hal]\nbackend = \"can\"\n[hal.can]\nrig_watchdog_s = 0.001\n",
     "hal.can.rig_watchdog_s", "must be > loop.period_s (0.005)"),
    ("daq offset past the card clamp", "[hal]\nbackend = \"daq\"\n[hal.daq]\nao_offset_v = 6\n",
     "hal.daq.ao_offset_v", "maps [rig.u_min_v, rig.u_max_v] to [3.0, 11.0] V, outside the"
     " card's [0.0, 10.0] V"),
    ("bad aref", "[hal.daq]\naref = \"gnd\"\n", "hal.daq.aref",
     "must be one of \"ground\", \"common\", \"diff\", \"other\""),
    ("empty serial port", "[hal.serial]\nport = \"\"\n", "hal.serial.port",
     "must be a non-empty string"),
    ("socket path too long", f"[control]\nsocket_path = \"/tmp/{'s' * 120}\"\n",
     "control.socket_path", "at most 107 bytes"),
    ("ring too small", "[telemetry]\nring_capacity = 10\n", "telemetry.ring_capacity",
     "must be >= 20 (two drain intervals of rows"),
    ("date for a number", "[loop]\nperiod_s = 2024-01-01\n", "loop.period_s",
     "expected a number, got a date/time"),
    # bounds of what multiplies work, memory or the time to stop, each with its reason
    ("period too short", "[controller]\nmodel = \"derived\"\n[loop]\nperiod_s = 1e-5\n",
     "loop.period_s", "must be >= 0.0001 and < 1 (a cycle reads, estimates, solves a QP"),
    ("sim step too small", "[hal.sim]\nmax_step_s = 1e-12\n", "hal.sim.max_step_s",
     "must be >= loop.period_s / 10000 (5e-07): at most 10000 integration sub-steps"),
    ("stuck window too long", "[safety]\nstuck_samples = 100000000\n", "safety.stuck_samples",
     "must be <= 1 s / loop.period_s (200.0): a stuck sensor must be found within 1 s"),
    ("innovation window too long", "[safety]\nimplausible_window_samples = 201\n",
     "safety.implausible_window_samples", "must be <= 1 s / loop.period_s (200.0)"),
    ("slew too slow to ramp down", "[rig]\nslew_v_per_s = 1e-9\n", "rig.slew_v_per_s",
     "must be >= (rig.u_max_v - rig.u_min_v) / 5 s (1.6): the ramp to the safe value ends"
     " within 5 s, so a stop ends within 15 s, inside the service unit's TimeoutStopSec"),
    ("landing too slow", "[safety]\nlanding_rate_v_per_s = 1e-9\n",
     "safety.landing_rate_v_per_s", "must be >= (safety.y_max_v - safety.y_min_v) / 5 s (0.8)"),
    ("landing timeout too long", "[safety]\nlanding_timeout_s = 60\n",
     "safety.landing_timeout_s", "must be > 0 and <= 5.0 (a stop (landing, then the ramp)"
     " ends within 15 s"),
    ("plain horizon past its rounding", "[controller]\nprediction = \"plain\"\n"
     "prediction_horizon = 150\n", "controller.prediction_horizon",
     "must be <= ln(2000) / ln(lam) (51): with prediction = \"plain\""),
    ("bank too large", "[controller]\nmodel = \"scheduled\"\nschedule_spacing_v = 1e-4\n",
     "controller.schedule_spacing_v", "must be >= 0.06349206349206349 (the envelope within the"
     " output limits / 63): at most 64 models in the bank"),
    ("watchdog past the protocol", "[hal.serial]\nrig_watchdog_s = 100\n",
     "hal.serial.rig_watchdog_s", "must be >= 0.001 and <= 60 (the rig protocol's CONFIG"
     " carries a watchdog of 1 to 60000 ms)"),
    ("ring past the statistics", "[telemetry]\nring_capacity = 65536\n",
     "telemetry.ring_capacity", "must be >= 1 and <= 65535 (the statistics ring"),
    ("drain too often", "[telemetry]\ndrain_interval_s = 1e-9\n",
     "telemetry.drain_interval_s", "must be >= 0.001 (the writer wakes at most 1000 times"),
]


@pytest.mark.parametrize(("case", "text", "path", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_config_gives_its_precise_message(case: str, text: str, path: str,
                                              message: str) -> None:
    probs = problems_of(text)
    assert [p.path for p in probs] == [path], [p.message for p in probs]
    assert message in probs[0].message
    assert probs[0].expected
    assert probs[0].message.startswith(("must", "expected", "unknown", "missing", "needs",
                                        "maps", "a repeated"))


def test_line_format_is_source_path_value_message() -> None:
    assert lines_of("[controller]\ncontrol_horizon = 12\nprediction_horizon = 10\n") == [
        "config.toml: controller.control_horizon = 12: must be <= controller.prediction_horizon"
        " (10)"]
    assert lines_of("[hal]\nbackend = \"usb\"\n") == [
        'config.toml: hal.backend = "usb": must be one of "sim", "serial", "can", "daq"']
    probs = problems_of("[controller]\ncontrol_horizon = 12\nprediction_horizon = 10\n")
    assert probs[0] == ConfigProblem(
        "controller.control_horizon", 12, "<= controller.prediction_horizon (10)",
        "must be <= controller.prediction_horizon (10)")


def test_toml_syntax_error_has_line_and_column(tmp_path: Path) -> None:
    f = tmp_path / "broken.toml"
    f.write_text("[controller]\nrho = \n")
    with pytest.raises(ConfigError) as info:
        load_config(f)
    assert str(info.value) == f"{f}: line 2, column 7: invalid TOML: Invalid value"
    assert info.value.problems[0].expected == "valid TOML"


def test_duplicate_key_is_a_syntax_error(tmp_path: Path) -> None:
    f = tmp_path / "dup.toml"
    f.write_text("[loop]\nperiod_s = 0.005\nperiod_s = 0.004\n")
    with pytest.raises(ConfigError, match=r"line 3, column \d+: invalid TOML"):
        load_config(f)


def test_unreadable_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read the file"):
        load_config(tmp_path / "missing.toml")
    f = tmp_path / "latin1.toml"
    f.write_bytes(b"# caf\xe9\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_config(f)


# ----------------------------------------------------------------- all problems at once

def test_every_problem_is_reported_at_once(tmp_path: Path) -> None:
    f = tmp_path / "many.toml"
    f.write_text("""
        [controller]
        horizn = 20
        control_horizon = 12
        prediction_horizon = 10
        solver = "osqp"
        rho = -1
        [hal]
        backend = "usb"
        [telemetry]
        bind_ip = "192.168.1.4"
        [rig]
        u_min_v = 6
        [[reference.profile]]
        t_s = 0
        r_v = 3
    """)
    with pytest.raises(ConfigError) as info:
        load_config(f)
    paths = [p.path for p in info.value.problems]
    # the single-key problems in file order, then the cross-field rules
    assert paths == [
        "controller.horizn", "controller.solver", "controller.rho", "hal.backend",
        "telemetry.bind_ip",
        "controller.control_horizon", "rig.u_min_v",
        "reference.profile[0].r_v", "reference.profile[0].r_v",  # limits, then envelope
    ]
    text = str(info.value).splitlines()
    assert len(text) == len(paths)
    assert all(line.startswith(f"{f}: ") for line in text)


def test_a_cross_field_rule_is_skipped_when_its_keys_are_bad() -> None:
    # inverted limits: one message, not one more per reference step / landing / y_bar
    assert [p.path for p in problems_of("[controller]\ny_min_v = 2\ny_max_v = -2\n")] == [
        "controller.y_min_v"]
    # a section that is not a table: its keys take their defaults, no rule complains about them
    assert [p.path for p in problems_of("controller = 3\n[loop]\nperiod_s = 0.002\n")] == [
        "controller"]
    # a bad horizon type: no M <= N message on top
    assert [p.path for p in problems_of("[controller]\nprediction_horizon = \"x\"\n")] == [
        "controller.prediction_horizon"]


def test_problems_in_different_steps_are_all_reported() -> None:
    probs = problems_of("""
        [[reference.profile]]
        t_s = 0.5
        r_v = 0
        [[reference.profile]]
        t_s = 0.2
        r_v = 3
    """)
    assert [p.path for p in probs] == [
        "reference.profile[0].t_s", "reference.profile[1].t_s",
        "reference.profile[1].r_v", "reference.profile[1].r_v"]


# ----------------------------------------------------------------- printing

def test_format_effective_round_trips_the_defaults() -> None:
    text = format_effective(Config(), source="config.toml")
    assert text.startswith("# Effective configuration from config.toml")
    assert "  # default:" not in text
    assert parse_config(tomllib.loads(text), "printed") == Config()


def test_format_effective_round_trips_and_marks_changes() -> None:
    cfg = parse_config(tomllib.loads("""
        [controller]
        model = "derived"
        y_bar_v = 0.25
        eta = 0.5
        [loop]
        cpu_affinity = [0]
        [hal]
        backend = "can"
        [hal.sim]
        noise_std_v = 0.01
        [reference]
        profile = [{t_s = 0, r_v = 0.1}, {t_s = 0.5, r_v = -0.1}]
    """), "x")
    text = format_effective(cfg)
    assert parse_config(tomllib.loads(text), "printed") == cfg
    assert 'backend = "can"  # default: "sim"' in text
    assert "eta = 0.5  # default: 0.0" in text
    assert "cpu_affinity = [0]  # default: []" in text
    assert "# changed from the default profile" in text


def test_config_to_toml_and_dict_agree() -> None:
    assert tomllib.loads(config_to_toml(Config())) == config_to_dict(Config())
    d = config_to_dict(Config())
    assert d["controller"]["prediction_horizon"] == 20
    assert d["reference"]["profile"][1] == {"t_s": 1.0, "r_v": 0.2}
    assert d["loop"]["cpu_affinity"] == []


@settings(max_examples=60, deadline=None)
@given(
    path=st.text(min_size=1, max_size=40).filter(lambda s: s.strip() != "" and "\x00" not in s),
    m_kg=st.floats(min_value=0.01, max_value=0.03),
    seed=st.integers(min_value=0, max_value=2**63 - 1),
    cpus=st.lists(st.integers(min_value=0, max_value=255), unique=True, max_size=4),
)
def test_printed_config_round_trips(path: str, m_kg: float, seed: int, cpus: list[int]) -> None:
    base = Config()
    cfg = dataclasses.replace(
        base,
        rig=dataclasses.replace(base.rig, m_kg=m_kg),
        hal=dataclasses.replace(base.hal, sim=dataclasses.replace(base.hal.sim, seed=seed)),
        loop=dataclasses.replace(base.loop, cpu_affinity=tuple(cpus)),
        telemetry=dataclasses.replace(base.telemetry, record_dir=path),
    )
    assert parse_config(tomllib.loads(format_effective(cfg)), "printed") == cfg
    assert parse_config(tomllib.loads(config_to_toml(cfg, comments=True)), "printed") == cfg


def test_shipped_1khz_example_loads_and_tracks_in_virtual_time() -> None:
    from maglev_rt.config import load_config, with_overrides
    from maglev_rt.runtime.session import build_session, summarise

    cfg = load_config(ROOT / "docs" / "examples" / "1khz.toml")
    assert cfg.loop.period_s == 0.001 and cfg.controller.model == "derived"
    cfg = with_overrides(cfg, {"telemetry.enabled": False})
    s = build_session(cfg, "virtual", 5.0)
    s.run()
    d = summarise(s)
    assert d["faults"] == [] and d["final_state"] == "safe", d["faults"]
    t, y, r = (s.stats.retained(k) for k in ("t_s", "y_v", "r_v"))
    for t_check, r_want in ((0.9, 0.0), (3.9, 0.2)):  # settled on each step of the profile
        i = int(np.searchsorted(t, t_check))
        assert r[i] == r_want and abs(y[i] - r_want) < 0.005


@pytest.mark.parametrize(("text", "value"), [("true", True), ("false", False),
                                              ('"auto"', "auto")])
def test_sched_fifo_takes_true_false_or_auto(text: str, value: object) -> None:
    assert parse_config(tomllib.loads(f"[loop]\nsched_fifo = {text}\n"), "x").loop.sched_fifo == value
    assert Config().loop.sched_fifo == "auto"


@pytest.mark.parametrize(("text", "msg"), [
    ('"yes"', 'loop.sched_fifo = "yes": must be true, false or "auto"'),
    ('"true"', '(write true or false without quotes)'),
    ("1", 'expected true, false or "auto", got an integer')])
def test_sched_fifo_bad_values_are_refused(text: str, msg: str) -> None:
    assert any(msg in line for line in lines_of(f"[loop]\nsched_fifo = {text}\n"))


def test_the_shipped_config_toml_says_what_the_schema_says() -> None:
    """``config.toml`` after its header is exactly what the schema prints (every key's
    default and its description): a description changed in the schema shows here."""
    shipped = (Path(__file__).resolve().parents[1] / "config.toml").read_text()
    printed = config_to_toml(Config(), comments=True)
    assert printed.strip() in shipped, "config.toml is out of date: reprint its body with " \
        "config_to_toml(Config(), comments=True)"


@pytest.mark.parametrize(("key", "table", "why"), [
    ("qp_kernel", "controller", "the compiled walk always runs"),
    ("kernel", "hal.sim", "the compiled plant always runs")])
def test_a_removed_key_still_loads_with_one_warning(tmp_path: Path, key: str, table: str,
                                                    why: str) -> None:
    """A file written for an older release keeps loading: the removed key is ignored and
    named in a warning (check-config prints it)."""
    f = tmp_path / "old.toml"
    f.write_text(f"[{table}]\n{key} = \"c\"\n")
    with pytest.warns(ConfigWarning) as caught:
        assert load_config(f) == Config()
    assert [str(w.message) for w in caught] == [f"{table}.{key} is gone: {why}; remove the key"]
    section: object = Config()
    for name in table.split("."):
        section = getattr(section, name)
    assert not hasattr(section, key)


def test_with_overrides_validates_like_a_file_and_rejects_unknown_keys() -> None:
    from maglev_rt.config import with_overrides
    cfg = with_overrides(Config(), {"controller.prediction_horizon": 10, "hal.sim.seed": 3})
    assert cfg.controller.prediction_horizon == 10 and cfg.hal.sim.seed == 3
    for dotted in ("controller.horizon", "nosuch.key", "rig.m_kg.x"):
        with pytest.raises(ConfigError, match=f"unknown key `{dotted}`"):
            with_overrides(Config(), {dotted: 1})
    with pytest.raises(ConfigError, match=r"controller\.control_horizon"):
        with_overrides(Config(), {"controller.prediction_horizon": 2})
