"""The reference firmware in ``firmware/``: its C unit tests, both builds, and the daemon
against the C host build over a pty (cross-implementation HIL: the firmware's protocol was
written from ``docs/serial-protocol.md``, not from ``hal/protocol.py``).

Compiled with the system C compiler into a temporary directory (never into the source
tree); skipped with the Debian package to install when a compiler is missing (a failure
in CI, see tests/conftest.py).
"""

from __future__ import annotations

import json
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hal.base import Sample
from hal.serial import SerialRig
from tests.conftest import default_device
from tests.test_hil import (
    LEVITATING,
    run_daemon,
    serial_config,
    sigkill_daemon_until_the_trip,
    start_emulator,
    start_serial_rig,
    stop,
    watchdog_trip,
)

ROOT = Path(__file__).resolve().parents[1]
FIRMWARE = ROOT / "firmware"
EXE = [sys.executable, "-m", "maglev_rt.cli"]

pytestmark = pytest.mark.requires("cc", "make")


def make(target: str, build_dir: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["make", "-C", str(FIRMWARE), target, f"B={build_dir}"],
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def fw_host(tmp_path_factory: pytest.TempPathFactory) -> Path:
    b = tmp_path_factory.mktemp("fw-build")
    r = make("host", b)
    assert r.returncode == 0, r.stdout + r.stderr
    return b / "host" / "maglev-fw-host"


def start_firmware(exe: Path, *flags: str) -> tuple[subprocess.Popen[str], str]:
    return start_serial_rig([str(exe), *flags], "the firmware printed no URL")


# Both rigs run with the same config. A stale-sample timeout of 60 ms instead of 20 ms keeps a
# busy 2-core machine (both rigs are real-time processes competing with the daemon) from
# ending a tracking comparison early; the stale-data fault itself is tested with the default
# in tests/test_hil.py and by test_dead_c_firmware_drives_the_daemon_safe below.
TRACKING = "[safety]\nstale_timeout_s = 0.06\n"


def rig_latency(err: str) -> dict[str, float]:
    """The rig's exit summary (the emulator's and the C host build's, the same lines):
    sample-to-command latency and sample age of the paired commands, and the answers."""
    m = re.search(r"sample_to_command_us p50 ([\d.]+) p99 ([\d.]+) max ([\d.]+) \((\d+)", err)
    a = re.search(r"sample_age_us p50 ([\d.]+) p99 ([\d.]+) max ([\d.]+)", err)
    n = re.search(r"answers (\d+) paired, (\d+) duplicate, (\d+) stale, (\d+) reordered", err)
    assert m and a and n, err
    return {"p50": float(m[1]), "p99": float(m[2]), "max": float(m[3]), "count": int(m[4]),
            "age_p50": float(a[1]), "age_p99": float(a[2]), "paired": int(n[1]),
            "duplicate": int(n[2]), "stale": int(n[3]), "reordered": int(n[4])}


def assert_both_ends_agree(d: dict, lat: dict[str, float]) -> None:
    """The rig's exact figure for each command paired with its sample is the daemon's
    (sample arrival to command written) plus the pty's transfer both ways: larger, by
    less than a period on a loaded machine, never smaller by more than the write. The
    rig paired nearly every command and saw none reordered; its duplicates are the
    commands the daemon wrote after a stale read (``answers_repeated``)."""
    daemon, dev = d["sample_to_command_us"], d["device"]
    assert daemon["p50"] - 100.0 <= lat["p50"] <= daemon["p50"] + 5000.0, (daemon, lat)
    assert lat["age_p50"] >= lat["p50"]
    assert lat["paired"] >= 0.9 * dev["commands_sent"] and lat["reordered"] == 0
    assert lat["duplicate"] == dev["answers_repeated"]
    assert dev["rig_s2c_us"] > 0 and dev["rig_answers_reordered"] == 0


def rig_after_the_trip(port: str) -> SerialRig:
    """What the rig itself says once its watchdog tripped, read over the pty by another
    host for 0.3 s (after the slew from the last command to -3 V: at most 0.16 s)."""
    time.sleep(0.2)
    rig = default_device("serial", port, read_timeout_s=0.01)
    rig.open()
    try:
        s = Sample()
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            rig.read(s)
    finally:
        rig.close()
    return rig


def test_c_core_unit_tests_pass(tmp_path: Path) -> None:
    r = make("test", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\d+ checks, 0 failed", r.stdout), r.stdout


@pytest.mark.requires("arm-none-eabi-gcc")
def test_arm_cortex_m4_build_of_the_core(tmp_path: Path) -> None:
    r = make("arm", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    lib = tmp_path / "arm" / "libmaglevfw.a"
    assert lib.exists()
    assert "-mcpu=cortex-m4 -mthumb" in r.stdout and "-Werror" in r.stdout
    objdump = subprocess.run(["arm-none-eabi-objdump", "-f", str(lib)], capture_output=True,
                             text=True, check=True).stdout
    assert "elf32-littlearm" in objdump


def test_firmware_host_build_prints_its_url_and_usage_errors_exit_2(fw_host: Path) -> None:
    p, path = start_firmware(fw_host)
    try:
        assert Path(path).exists()
    finally:
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=10)
    assert p.returncode == 0 and "sample_to_command_us" in err
    r = subprocess.run([str(fw_host), "--watchdog-ms", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--watchdog-ms" in r.stderr


@pytest.fixture(scope="module")
def emulator_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    """The default step against the Python emulator: the numbers to compare with."""
    tmp = tmp_path_factory.mktemp("emu")
    emu, port = start_emulator(*LEVITATING)  # both rigs boot on the support otherwise
    try:
        code, d, out = run_daemon(serial_config(tmp, port, TRACKING), tmp, 2.5)
    finally:
        err = stop(emu)
    assert code == 0, out + err
    return d, rig_latency(err)


def test_daemon_levitates_the_c_firmware_like_the_python_emulator(
        fw_host: Path, tmp_path: Path, emulator_run: tuple[dict, dict]) -> None:
    fw, port = start_firmware(fw_host, *LEVITATING)
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port, TRACKING), tmp_path, 2.5)
    finally:
        err = stop(fw)
    assert code == 0, out + err
    assert d["faults"] == [] and d["final_state"] == "safe"
    emu_d, emu_lat = emulator_run
    rms_fw, rms_emu = d["rms_tracking_error_v"], emu_d["rms_tracking_error_v"]
    # the same plant and rules in two implementations: the same tracking, within what
    # real-time jitter on a shared machine costs either run (the bound of tests/test_hil.py)
    assert rms_fw < 1.5 * rms_emu + 0.002 and rms_emu < 1.5 * rms_fw + 0.002, (rms_fw, rms_emu)
    assert d["clock_source"] == "rig" and d["device"]["rig_watchdog_ms"] == 50
    assert "config: watchdog 50 ms" in err
    assert d["device"]["frames_ok"] > 400 and d["device"]["rejected_bad_crc"] == 0
    lat = rig_latency(err)
    assert lat["count"] > 400 and 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert set(d["sample_to_command_us"]) == {"p50", "p99", "max"}
    assert_both_ends_agree(d, lat)
    assert_both_ends_agree(emu_d, emu_lat)
    print(json.dumps({"firmware": {"rms_v": rms_fw, "rig_us": lat,
                                   "daemon_us": d["sample_to_command_us"]},
                      "emulator": {"rms_v": rms_emu, "rig_us": emu_lat,
                                   "daemon_us": emu_d["sample_to_command_us"]}}))


def test_corrupted_frames_from_the_c_firmware_are_counted_and_dropped(
        fw_host: Path, tmp_path: Path, emulator_run: tuple[dict, dict]) -> None:
    fw, port = start_firmware(fw_host, *LEVITATING, "--corrupt-rate", "0.05", "--seed", "3")
    try:
        code, d, out = run_daemon(serial_config(tmp_path, port, TRACKING), tmp_path, 2.5)
    finally:
        err = stop(fw)
    assert code == 0, out + err
    rejected = sum(v for k, v in d["device"].items() if k.startswith("rejected_"))
    assert rejected > 5 and d["device"]["rejected_bad_crc"] > 0, d["device"]
    assert d["device"]["seq_lost"] > 0  # a corrupted SAMPLE is a lost one
    assert d["faults"] == []
    assert d["rms_tracking_error_v"] < 1.5 * emulator_run[0]["rms_tracking_error_v"] + 0.003


def test_dead_c_firmware_drives_the_daemon_safe(fw_host: Path, tmp_path: Path) -> None:
    fw, port = start_firmware(fw_host)
    daemon = subprocess.Popen([*EXE, "run", "--config", str(serial_config(tmp_path, port)),
                               "--duration", "30", "--quiet"], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(1.5)
        fw.kill()
        out, _ = daemon.communicate(timeout=20)
    finally:
        if daemon.poll() is None:
            daemon.kill()
        fw.wait(5)
    assert daemon.returncode == 4, out
    assert re.search(r"faults: link lost: serial: ", out), out  # the pty closed with it


def test_sigkilled_daemon_leaves_the_c_firmware_coil_safe_within_the_watchdog(
        fw_host: Path, tmp_path: Path) -> None:
    fw, port = start_firmware(fw_host)  # boots with 100 ms; the daemon configures 50 ms
    try:
        line, t_kill, t_trip = sigkill_daemon_until_the_trip(fw, port, tmp_path, "the firmware")
        rig = rig_after_the_trip(port)
    finally:
        stop(fw)
    after_ms, coil_v = watchdog_trip(line)
    # the configured 50 ms (it boots with 100 ms) + one 1 ms tick + scheduling, the same
    # allowance as the emulator's test
    assert after_ms <= 50.0 + 5.0 + 1.0
    assert coil_v == -3.0
    assert t_trip - t_kill < 1.0
    assert rig.watchdog_tripped and rig.u_applied_v == pytest.approx(-3.0)


@pytest.mark.requires("arm-none-eabi-gcc")
def test_the_nucleo_build_is_warning_free_and_boots_from_flash(tmp_path: Path) -> None:
    """``make nucleo``: PORTING.md's board, register level, with -Werror and no warning at
    all (compiler or linker); the .bin starts with the vector table: the stack at the top
    of the F446's 128 kB of SRAM, the reset handler a Thumb address in its flash."""
    r = make("nucleo", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "-Werror" in r.stdout and "warning" not in (r.stdout + r.stderr).lower()
    assert "boards/stm32_link.c" in r.stdout  # the link and clock code QEMU's board runs
    image = (tmp_path / "nucleo.bin").read_bytes()
    sp, reset = struct.unpack_from("<2I", image)
    assert sp == 0x2000_0000 + 128 * 1024
    assert reset & 1 and 0x0800_0000 <= reset - 1 < 0x0800_0000 + len(image)
    assert (tmp_path / "nucleo.elf").exists()


def test_the_host_and_qemu_builds_simulate_the_nominal_rig_with_the_packages_plant() -> None:
    """``host/main.c`` and the QEMU board set up the plant ``hal._simplant`` compiles in
    (``host/plant.c``'s ``plant_nominal``) with the constants of
    :class:`~maglev_rt.control.plant.PlantParams`."""
    from maglev_rt.control.plant import PlantParams

    plant = (FIRMWARE / "host/plant.c").read_text()
    defined = {k: float(v) for k, v in re.findall(r"#define (\w+) \(?(-?[\d.e-]+)\)?\n", plant)}
    p = PlantParams()
    assert {k: defined[k] for k in ("M_KG", "G_M_PER_S2", "Y0_V", "GAMMA_V_PER_M", "I0_A",
                                    "RHO_A_PER_V", "K_N_M2_PER_A2")} == {
        "M_KG": p.m_kg, "G_M_PER_S2": p.g_m_per_s2, "Y0_V": p.y0_v,
        "GAMMA_V_PER_M": p.gamma_v_per_m, "I0_A": p.i0_a, "RHO_A_PER_V": p.rho_i_a_per_v,
        "K_N_M2_PER_A2": p.k_n_m2_per_a2}
    for board in ("host/main.c", "boards/board_qemu.c"):
        assert "plant_nominal(&" in (FIRMWARE / board).read_text(), board
