"""The ``maglev-rt`` command as a real subprocess: real time, signals, ctl, exit codes."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import missing

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "maglev_rt.cli"]


def write_config(tmp: Path, extra: str = "", name: str = "cfg.toml") -> Path:
    p = tmp / name
    p.write_text(f'[control]\nsocket_path = "{tmp / "ctl.sock"}"\n'
                 "[telemetry]\nenabled = false\n" + extra)
    return p


def start(cfg: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*EXE, "run", "--config", str(cfg), *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(path: Path, timeout_s: float = 15.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not path.exists():
        assert time.monotonic() < t_end, f"{path} never appeared"
        time.sleep(0.05)


def ctl(cfg: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*EXE, "ctl", "--config", str(cfg), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=20)


def test_sigterm_lands_ramps_and_writes_stats(tmp_path: Path) -> None:
    cfg = write_config(tmp_path)
    stats = tmp_path / "stats.json"
    p = start(cfg, "--duration", "3", "--stats-json", str(stats))
    wait_for(tmp_path / "ctl.sock")
    time.sleep(1.5)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0, out
    assert "stop: signal SIGTERM" in out and "ramp_down -> safe" in out
    d = json.loads(stats.read_text())
    assert d["final_state"] == "safe" and d["faults"] == []
    assert d["stop_reason"] == "signal SIGTERM"
    assert d["cycles"] > 200 and d["period_s"] == 0.005
    assert not (tmp_path / "ctl.sock").exists()  # removed on exit


def test_ctl_setpoint_status_and_stop(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, "[reference]\nprofile = [{t_s = 0.0, r_v = 0.0}]\n")
    p = start(cfg, "--duration", "30", "--quiet")
    sock = tmp_path / "ctl.sock"
    wait_for(sock)
    try:
        assert stat.S_IMODE(os.stat(sock).st_mode) == 0o600
        time.sleep(0.3)
        ok = ctl(cfg, "setpoint", "0.3")
        assert ok.returncode == 0, ok.stdout + ok.stderr
        bad = ctl(cfg, "setpoint", "5")
        assert bad.returncode == 1 and "refused" in (bad.stdout + bad.stderr)
        time.sleep(1.0)
        st = ctl(cfg, "status", "--json")
        assert st.returncode == 0, st.stderr
        status = json.loads(st.stdout)
        status = status.get("status", status)
        assert status["r_v"] == pytest.approx(0.3) and abs(status["y_v"] - 0.3) < 0.02
        assert ctl(cfg, "stop").returncode == 0
        out, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    assert "stop: ctl stop command" in out


def test_ctl_without_daemon_says_so(tmp_path: Path) -> None:
    r = ctl(write_config(tmp_path), "status")
    assert r.returncode == 3 and "no maglev-rt daemon" in (r.stdout + r.stderr)


def test_bad_config_exits_2_before_touching_hardware(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[controller]\nprediction_horizon = 3\ncontrol_horizon = 4\nhorizn = 1\n"
                   "[hal]\nbackend = \"daq\"\n")
    r = subprocess.run([*EXE, "run", "--config", str(cfg)], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2
    assert "controller.control_horizon" in r.stderr and "controller.horizn" in r.stderr
    assert "comedi" not in r.stderr  # nothing was opened
    c = subprocess.run([*EXE, "check-config", str(cfg)], cwd=ROOT, capture_output=True,
                       text=True, timeout=30)
    assert c.returncode == 2 and "did you mean" in c.stderr
    good = subprocess.run([*EXE, "check-config", str(ROOT / "config.toml")], cwd=ROOT,
                          capture_output=True, text=True, timeout=30)
    assert good.returncode == 0 and "prediction_horizon = 20" in good.stdout


def test_usage_and_device_errors(tmp_path: Path) -> None:
    serial = write_config(tmp_path, '[hal]\nbackend = "serial"\n')
    r = subprocess.run([*EXE, "run", "--config", str(serial), "--clock", "virtual"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "virtual needs the simulated rig" in r.stderr
    daq = write_config(tmp_path, '[hal]\nbackend = "daq"\n[hal.daq]\ndevice = "/dev/nonexistent-comedi"\n')
    r = subprocess.run([*EXE, "run", "--config", str(daq), "--duration", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 3, r.stderr
    if missing("libcomedi") is None:  # the library is there: the device is what is missing
        assert "/dev/nonexistent-comedi" in r.stderr
    else:  # the library is what is missing, and the error names its package
        assert "libcomedi0" in r.stderr


def test_virtual_clock_run_is_fast_and_reports(tmp_path: Path) -> None:
    stats = tmp_path / "s.json"
    r = subprocess.run([*EXE, "run", "--config", str(write_config(tmp_path)), "--clock",
                        "virtual", "--duration", "20", "--stats-json", str(stats)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(stats.read_text())
    assert d["clock"] == "virtual" and d["cycles"] >= 4000 and d["final_state"] == "safe"


def test_second_daemon_on_the_same_socket_is_refused_before_touching_its_device(
        tmp_path: Path) -> None:
    cfg = write_config(tmp_path)
    first = start(cfg, "--duration", "20", "--quiet")
    try:
        wait_for(tmp_path / "ctl.sock")
        # same socket, and a device that would fail loudly if it were opened
        second_cfg = write_config(tmp_path, '[hal]\nbackend = "daq"\n'
                                  '[hal.daq]\ndevice = "/dev/nonexistent-comedi"\n',
                                  name="second.toml")
        r = subprocess.run([*EXE, "run", "--config", str(second_cfg), "--duration", "1"],
                           cwd=ROOT, capture_output=True, text=True, timeout=30)
        assert r.returncode == 2, r.stderr
        assert "control socket" in r.stderr and "nonexistent-comedi" not in r.stderr
        assert ctl(cfg, "stop").returncode == 0  # the first daemon is untouched
        out, _ = first.communicate(timeout=30)
        assert first.returncode == 0, out
    finally:
        if first.poll() is None:
            first.kill()


def test_check_config_into_a_closed_pipe_exits_without_a_traceback(tmp_path: Path) -> None:
    """``maglev-rt check-config FILE | head -1``: the reader is gone before the write."""
    for cmd in (["check-config", str(ROOT / "config.toml")], ["--help"], ["ctl", "--help"]):
        r_fd, w_fd = os.pipe()
        os.close(r_fd)  # the reader has gone away: every write gets EPIPE
        try:
            p = subprocess.run([*EXE, *cmd], cwd=ROOT, stdout=w_fd, stderr=subprocess.PIPE,
                               text=True, timeout=30)
        finally:
            os.close(w_fd)
        assert "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr, p.stderr
        # 141 = 128 + SIGPIPE; argparse's --help swallows the error itself and exits 0
        assert p.returncode == (141 if cmd[0] == "check-config" else 0) or \
            p.returncode in (0, 141), (cmd, p.returncode, p.stderr)
    sh = subprocess.run(f"{sys.executable} -m maglev_rt.cli check-config config.toml | head -1",
                        shell=True, cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert sh.stdout.startswith("# Effective configuration") and "Traceback" not in sh.stderr


def test_ctl_requests_accepted_and_refused_are_in_the_recording_and_the_output(
        tmp_path: Path) -> None:
    """``ctl setpoint 0.3``, a refused ``ctl setpoint 9``, a malformed request and ``stop``:
    each is an event in ``/events`` of the recording, a line of the daemon's output and a
    count in the summary; the ``status`` polls are counted in the summary, not logged."""
    from tools.plot_recording import read_recording

    port = _free_tcp_port()
    # SCHED_FIFO where permitted: this test is about the audit trail, and on a machine
    # loaded by other test runs a stalled loop could drop the sphere (a fault) mid-test
    cfg = write_config(tmp_path, "[reference]\nprofile = [{t_s = 0.0, r_v = 0.0}]\n"
                       "[loop]\nsched_fifo = true\n")
    cfg.write_text(cfg.read_text().replace("enabled = false", f"grpc_port = {port}"))
    rrd, stats = tmp_path / "run.rrd", tmp_path / "s.json"
    p = start(cfg, "--duration", "30", "--quiet", "--record", str(rrd), "--stats-json",
              str(stats))
    try:
        wait_for(tmp_path / "ctl.sock", 60)
        wait_running(cfg)
        def died() -> str:
            p.kill()
            return p.communicate(timeout=30)[0]

        assert ctl(cfg, "setpoint", "0.3").returncode == 0, died()
        assert ctl(cfg, "setpoint", "9").returncode == 1, died()
        assert ctl(cfg, "status").returncode == 0, died()
        import socket as _s
        with _s.socket(_s.AF_UNIX) as c:  # a malformed request, straight on the socket
            c.connect(str(tmp_path / "ctl.sock"))
            c.sendall(b'{"cmd": "setpiont"}\n')
            assert b"did you mean" in c.recv(4096)
        assert ctl(cfg, "stop").returncode == 0
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    lines = out.splitlines()
    ok = [ln for ln in lines if "[ctl]" in ln and "setpoint r_v=0.3: accepted" in ln]
    bad = [ln for ln in lines if "[refused]" in ln and "setpoint r_v=9.0: refused" in ln]
    assert ok and bad and "warning" in bad[0] and "must be within" in bad[0], out
    assert not any("ctl status:" in ln for ln in lines)  # polls: counted, not logged
    assert any("ctl request: refused" in ln and "setpiont" in ln for ln in lines)
    assert any("ctl stop: accepted" in ln for ln in lines)
    events = [(lv, txt) for _, _, lv, txt in read_recording(rrd).events]
    assert ("INFO", next(t for _, t in events if "r_v=0.3: accepted" in t)) in events
    assert ("WARN", next(t for _, t in events if "r_v=9.0: refused" in t)) in events
    d = json.loads(stats.read_text())
    counts = d["event_counts"]
    # the setpoint and the stop; wait_running's status polls and ours are counted apart
    assert counts["ctl_accepted"] == 2 and counts["ctl_refused"] == 2, counts
    assert d["ctl_status_polls"] >= 2


def wait_running(cfg: Path, timeout_s: float = 60.0) -> None:
    t_end = time.monotonic() + timeout_s
    while True:
        st = ctl(cfg, "status", "--json")
        if st.returncode == 0 and '"running"' in st.stdout:
            return
        assert time.monotonic() < t_end and '"fault"' not in st.stdout.replace(
            '"fault": ""', ""), st.stdout + st.stderr
        time.sleep(0.2)


def _free_tcp_port() -> int:
    import socket as _s

    with _s.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_log_format_json_is_one_object_per_line(tmp_path: Path) -> None:
    r = subprocess.run([*EXE, "run", "--config", str(write_config(tmp_path)), "--clock",
                        "virtual", "--duration", "1", "--log-format", "json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    objs = [json.loads(line) for line in r.stdout.splitlines()]
    kinds = [o["kind"] for o in objs]
    assert kinds[0] == "start" and kinds[-1] == "summary" and "event" in kinds
    assert objs[0]["config"] == str(tmp_path / "cfg.toml") and objs[0]["backend"] == "sim"
    assert all(o["level"] in ("info", "warning", "error") and o["ts"] for o in objs)
    assert objs[-1]["deadline_misses"] == 0 and objs[-1]["event_counts"]["faults"] == 0


def test_startup_line_names_the_config_or_the_defaults(tmp_path: Path) -> None:
    r = subprocess.run([*EXE, "run", "--clock", "virtual", "--duration", "0.5", "--no-record"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 0, r.stdout + r.stderr
    first = r.stdout.splitlines()[0]
    assert "config built-in defaults; device simulated rig; virtual clock" in first
    assert "live view" not in r.stdout  # a virtual run is over before anyone connects
    assert "warning" not in r.stderr and "stopped: end of run" in r.stdout
def test_virtual_run_from_the_support_captures_tracks_and_stops_normally(tmp_path: Path) -> None:
    """Issue 10's first criterion, as a user types it."""
    stats = tmp_path / "s.json"
    cfg = write_config(tmp_path, "[hal.sim]\ninitial_y_v = 2.5\n")
    r = subprocess.run([*EXE, "run", "--config", str(cfg), "--clock", "virtual", "--duration",
                        "15", "--stats-json", str(stats)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(stats.read_text())
    assert d["final_state"] == "safe" and d["faults"] == []
    assert d["stop_reason"].startswith("end of run") and d["rms_tracking_error_v"] < 0.06
    assert any("starting->capturing" in e for e in d["events"])
    assert any("landed" in e for e in d["events"])
