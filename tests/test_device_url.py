"""``--device URL``: one URL names the device (``maglev_rt/config/device_url.py``) and the CLI
paths that use it (``run``, ``check-config``, the emulator's first line)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from maglev_rt.config import ConfigError
from maglev_rt.config.device_url import (
    ACCEPTED_FORMS,
    DeviceUrlError,
    load_with_device,
    parse_device_url,
)

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "maglev_rt.cli"]


@pytest.mark.parametrize(("url", "expected"), [
    ("sim://?noise_std_v=0.01&k_scale=0.9",
     {"hal.backend": "sim", "hal.sim.noise_std_v": 0.01, "hal.sim.k_scale": 0.9}),
    ("sim://", {"hal.backend": "sim"}),
    ("serial:///dev/ttyACM0?baudrate=1000000",
     {"hal.backend": "serial", "hal.serial.port": "/dev/ttyACM0", "hal.serial.baudrate": 1000000}),
    ("can://socketcan/can0?node_id=1",
     {"hal.backend": "can", "hal.can.interface": "socketcan", "hal.can.channel": "can0",
      "hal.can.node_id": 1}),
    ("can://virtual/maglev",
     {"hal.backend": "can", "hal.can.interface": "virtual", "hal.can.channel": "maglev"}),
    ("comedi:///dev/comedi0?ai_channel=0",
     {"hal.backend": "daq", "hal.daq.device": "/dev/comedi0", "hal.daq.ai_channel": 0}),
])
def test_the_issue_s_urls_parse_to_their_section(url: str, expected: dict) -> None:
    assert parse_device_url(url) == expected
    cfg = load_with_device(None, url)
    assert cfg.hal.backend == expected["hal.backend"]


def test_query_values_are_validated_like_the_file() -> None:
    cfg = load_with_device(None, "serial:///dev/pts/7?read_timeout_s=0.001&rig_watchdog_s=0.2")
    assert cfg.hal.serial.port == "/dev/pts/7" and cfg.hal.serial.read_timeout_s == 0.001
    assert cfg.hal.serial.rig_watchdog_s == 0.2
    with pytest.raises(ConfigError, match=r"hal\.serial\.baudrate.*expected an integer"):
        load_with_device(None, "serial:///dev/ttyACM0?baudrate=fast")
    with pytest.raises(ConfigError, match=r"hal\.sim\.noise_std_v.*>= 0"):
        load_with_device(None, "sim://?noise_std_v=-1")
    with pytest.raises(ConfigError, match=r"hal\.can\.node_id"):
        load_with_device(None, "can://socketcan/can0?node_id=300")


@pytest.mark.parametrize("url", [
    "ttyACM0", "foo://x", "serial://dev/ttyACM0", "serial://", "can://socketcan",
    "can://socketcan/", "sim:///tmp", "sim://?bogus=1", "sim://?noise_std_v=0.1&noise_std_v=0.2",
    "serial:///dev/ttyACM0?port=/dev/ttyS0", "sim://?x", "comedi://", "serial:///dev/x#frag",
])
def test_malformed_urls_name_the_accepted_forms(url: str) -> None:
    with pytest.raises(DeviceUrlError) as e:
        load_with_device(None, url)
    for form in ACCEPTED_FORMS:
        assert form in str(e.value)


def test_malformed_device_exits_2_naming_the_accepted_forms(tmp_path: Path) -> None:
    for cmd in (["run", "--duration", "1"], ["check-config"]):
        r = subprocess.run([*EXE, *cmd, "--device", "serial:/dev/ttyACM0"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, r.stderr
        assert "accepted forms" in r.stderr and "can://socketcan/can0?node_id=1" in r.stderr
        assert "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # nothing opened, nothing left behind


def test_check_config_shows_the_effective_configuration_of_a_url(tmp_path: Path) -> None:
    r = subprocess.run([*EXE, "check-config", "--device",
                        "serial:///dev/ttyUSB0?baudrate=115200"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert 'backend = "serial"  # default: "sim"' in r.stdout
    assert 'port = "/dev/ttyUSB0"  # default: "/dev/ttyACM0"' in r.stdout
    assert "baudrate = 115200  # default: 1000000" in r.stdout


def test_run_with_a_sim_url_overrides_the_section(tmp_path: Path) -> None:
    stats = tmp_path / "s.json"
    r = subprocess.run([*EXE, "run", "--clock", "virtual", "--duration", "2", "--quiet",
                        "--no-record", "--stats-json", str(stats), "--device",
                        "sim://?noise_std_v=0.01&k_scale=0.9"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(stats.read_text())
    assert d["faults"] == [] and d["clock_source"] == "host"
    assert set(d["sample_to_command_us"]) == {"p50", "p99", "max"}


def test_a_file_rule_sees_the_url_s_backend(tmp_path: Path) -> None:

    cfg_path = tmp_path / "rig.toml"
    cfg_path.write_text('[loop]\nclock_source = "rig"\n')  # needs serial or CAN
    cfg = load_with_device(cfg_path, "serial:///dev/ttyACM0")
    assert cfg.hal.backend == "serial" and cfg.loop.clock_source == "rig"
    with pytest.raises(ConfigError, match=r"loop\.clock_source"):
        load_with_device(cfg_path, "sim://")
    assert load_with_device(None, "sim://?k_scale=0.9").hal.sim.k_scale == 0.9
