"""``maglev-rt view``: the web viewer on loopback, and in a real browser.

The browser test drives Debian's ``chromium`` with Playwright (LIBRARY-NOTES: software
rendering, plots after ~10-40 s) against ``maglev-rt view`` connected to a running daemon,
waits until the default blueprint's plot panels show the series (their colours on screen)
and saves ``artifacts/viewer.png``. It skips, with the reason, only when chromium or
Playwright is missing or chromium cannot be launched.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.codes import RAMP_DOWN, RUNNING, SAFE
from maglev_rt.runtime.session import build_session
from maglev_rt.services.recording import read_recording
from maglev_rt.services.telemetry import Telemetry, free_port
from maglev_rt.services.telemetry_writer import ENVELOPE_COLOR, STATE_COLORS, STYLE
from maglev_rt.services.viewer import open_url
from tests.test_telemetry import (
    ROOT,
    LineReader,
    assert_loopback_only,
    descendants,
    listening_sockets,
    rerun_env,
    write_config,
)

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking"]
ARTIFACTS = ROOT / "artifacts"
#: Series whose line colour must be on screen: y and r (gap vs reference), u commanded
#: (coil voltage), wake lateness (timing).
MUST_SEE = ("/plot/y", "/plot/r", "/plot/u_cmd", "/timing/lateness_us")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "maglev_rt.cli", *args]


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _stop(p: subprocess.Popen[str], sig: int = signal.SIGTERM, timeout_s: float = 20) -> int:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            return p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
            raise
    return int(p.returncode)


def test_view_serves_a_recording_on_loopback(tmp_path: Path) -> None:
    """``maglev-rt view --rrd``: the page is served, everything listens on loopback, SIGTERM
    stops the rerun binary too (no orphan)."""
    s = build_session(Config(), "virtual", 0.5)
    Telemetry(s, record_path=tmp_path / "r.rrd", grpc=False, mode="thread").start()
    s.run()
    web, grpc = free_port(), free_port()
    v = subprocess.Popen(_cli("view", "--rrd", str(tmp_path / "r.rrd"), "--port", str(web),
                              "--serve-grpc-port", str(grpc), "--state-dir",
                              str(tmp_path / "home")),
                         cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        assert v.stdout is not None
        out = LineReader(v.stdout)
        line = out.wait_for("maglev-rt view: open ", 30)
        assert open_url(web, f"rerun+http://127.0.0.1:{grpc}/proxy") in line
        end = time.monotonic() + 30
        while True:
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5).read()
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.2)
        assert b"<html" in page.lower()
        procs = descendants(v.pid)
        assert len(procs) >= 2  # maglev-rt view and the rerun binary
        socks = listening_sockets(procs)
        assert {("tcp", "127.0.0.1", web), ("tcp", "127.0.0.1", grpc)} <= set(socks), socks
        assert_loopback_only(socks)
        analytics = (tmp_path / "home" / ".config" / "rerun" / "analytics.json").read_text()
        assert '"analytics_enabled":false' in analytics.replace(" ", "")
    finally:
        rc = _stop(v)
    assert rc == 0, "".join(out.lines)
    for p in procs:
        assert not Path(f"/proc/{p}").exists() or "Z" in Path(f"/proc/{p}/stat").read_text() \
            .rsplit(")", 1)[1].split()[0], f"process {p} survived maglev-rt view"


def test_view_port_0_prints_the_port_bound(tmp_path: Path) -> None:
    """``view --port 0``: the printed URL names the port actually serving the page."""
    v = subprocess.Popen(_cli("view", "--grpc-port", str(free_port()), "--port", "0",
                              "--state-dir", str(tmp_path / "home")),
                         cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        assert v.stdout is not None
        out = LineReader(v.stdout)
        url = out.wait_for("maglev-rt view: open ", 30).split("open ", 1)[1].strip()
        port = int(url.split("127.0.0.1:", 1)[1].split("/", 1)[0])
        assert port != 0
        end = time.monotonic() + 30
        while True:
            try:
                assert b"<html" in urllib.request.urlopen(url, timeout=5).read().lower()
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.2)
    finally:
        assert _stop(v) == 0, "".join(out.lines)


def test_view_refuses_a_busy_port_before_printing_a_url(tmp_path: Path) -> None:
    """A busy web port: one line saying so, no URL printed, exit 2 (not Rerun's "Address
    already in use" after the URL, exit 1); a directory named x.rrd is called one."""
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        r = subprocess.run(_cli("view", "--grpc-port", str(free_port()), "--port", str(port)),
                           cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stdout == "" and "open" not in r.stderr
    assert r.stderr.strip() == (f"maglev-rt view: cannot listen on 127.0.0.1:{port} for the web "
                                "viewer (Address already in use): another viewer may hold it; "
                                "choose another with --port (0 picks a free one)"), r.stderr
    (tmp_path / "x.rrd").mkdir()
    r = subprocess.run(_cli("view", "--rrd", "x.rrd"), cwd=tmp_path, env=_env(),
                       capture_output=True, text=True, timeout=60)
    assert (r.returncode, r.stdout) == (2, "")
    assert r.stderr.strip() == "maglev-rt view: --rrd x.rrd: is a directory, not a recording file"


def test_no_escape_codes_from_rerun_into_a_pipe(tmp_path: Path) -> None:
    """Rerun colours its log lines even into a pipe: with stderr not a terminal, neither
    the daemon's writer child (a real-clock run with a recording) nor the viewer's child
    writes an escape code (RUST_LOG=info here, so that they log at all)."""
    env = {**_env(), "RUST_LOG": "info"}
    env.pop("NO_COLOR", None)
    cfg = write_config(tmp_path, free_port())
    r = subprocess.run(_cli("run", "--config", str(cfg), "--clock", "real", "--duration",
                            "0.5", "--record", str(tmp_path / "r.rrd")), cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert " INFO " in r.stderr and "re_" in r.stderr, r.stderr  # Rerun's own lines
    assert "\x1b[" not in r.stderr and "\x1b[" not in r.stdout, r.stderr
    v = subprocess.Popen(_cli("view", "--rrd", str(tmp_path / "r.rrd"), "--port", "0",
                              "--state-dir", str(tmp_path / "home")), cwd=tmp_path, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(4)
    _stop(v)
    assert v.stderr is not None and v.stdout is not None
    err = v.stderr.read()
    assert " INFO " in err and "\x1b[" not in err and "\x1b[" not in v.stdout.read(), err


def test_remote_viewer_recipe_over_a_tunnel_on_loopback(tmp_path: Path) -> None:
    """The README's remote recipe on loopback: the daemon streams on its port, a tunnel
    (a TCP forwarder standing in for ``ssh -L``) exposes it on another, and ``view
    --connect 127.0.0.1:TUNNEL`` names that stream; a Rerun client on the tunnel
    (``rerun --save``) receives the run's rows."""
    from maglev_rt.services.viewer import connect_url, rerun_binary
    from tools.live_lag import _forwarder

    grpc = free_port()
    cfg = write_config(tmp_path, grpc)
    tunnel, close_tunnel = _forwarder(grpc)  # the tool's forwarder, what ``ssh -L`` does
    assert connect_url(f"127.0.0.1:{tunnel}") == f"rerun+http://127.0.0.1:{tunnel}/proxy"
    assert connect_url("127.0.0.1") == "rerun+http://127.0.0.1:9876/proxy"
    assert connect_url("[::1]:9000") == "rerun+http://[::1]:9000/proxy"
    daemon = subprocess.Popen(_cli("run", "--config", str(cfg), "--clock", "real",
                                   "--duration", "4", "--no-record", "--quiet"),
                              cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    saved = tmp_path / "remote.rrd"
    try:
        assert daemon.stdout is not None
        LineReader(daemon.stdout).wait_for("live view rerun+http", 60)
        env = {**rerun_env(tmp_path), "RUST_LOG": "warn"}
        client = subprocess.Popen([str(rerun_binary()), "--save", str(saved),
                                   connect_url(f"127.0.0.1:{tunnel}")], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        assert daemon.wait(60) == 0
        time.sleep(1)
        _stop(client, signal.SIGINT, 20)
    finally:
        close_tunnel()
        _stop(daemon)
    rec = read_recording(saved)
    y = rec.series["/plot/y"]
    assert y.cycle.size > 400, y.cycle.size  # most of the 4 s at 200 Hz came through


def _colour_pixels(png: Path, rgb: tuple[int, int, int], tol: int = 16) -> int:
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(np.int16)
    return int((np.abs(a - np.array(rgb, dtype=np.int16)).max(axis=2) <= tol).sum())


def _long_rows(png: Path, rgb: tuple[int, int, int], min_px: int) -> list[int]:
    """Image rows with at least ``min_px`` pixels of colour ``rgb``: horizontal lines."""
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(np.int16)
    hit = (np.abs(a - np.array(rgb, dtype=np.int16)).max(axis=2) <= 16).sum(axis=1)
    return [int(r) for r in np.flatnonzero(hit >= min_px)]


def _bands(rows: list[int]) -> list[tuple[int, int]]:
    """Runs of adjacent rows (a line a few pixels thick is one band)."""
    out: list[tuple[int, int]] = []
    for r in rows:
        if out and r <= out[-1][1] + 2:
            out[-1] = (out[-1][0], r)
        else:
            out.append((r, r))
    return out


def _text_width(png: Path, box: tuple[float, float, float, float]) -> float:
    """How far dark text (Rerun's light theme) reaches across a region (fractions of the
    width and height: x0, y0, x1, y1), as a fraction of the region's width: a state's name is short, a fault's
    banner with its reason runs across the panel."""
    from PIL import Image

    a = np.asarray(Image.open(png).convert("L")).astype(np.int16)
    h, w = a.shape
    x0, y0, x1, y1 = box
    cols = np.flatnonzero((a[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w)] < 90).any(axis=0))
    return 0.0 if cols.size == 0 else float(cols[-1] + 1) / (int(x1 * w) - int(x0 * w))


#: The Status panel in a 1600x1000 page (top of the right column, column_shares 3:2).
STATUS_BOX = (0.605, 0.065, 1.0, 0.19)


@pytest.mark.requires("chromium", "playwright")
def test_browser_shows_the_blueprint_live(tmp_path: Path) -> None:
    """Chromium + Playwright: the served web viewer, connected to a running daemon, shows
    the blueprint's plot panels with the live series, the envelope's two lines on the gap
    panel with the gap between them (its fixed axis), the state by name (the running
    state's named series in its colour) and its name as one line in the Status panel; then
    a sensor fault's recording (``view --rrd``): the ramp_down and safe states' series and
    the banner, the fault's heading above the state in the Status panel (its text, the
    reason, is checked in the recording by ``tests/test_telemetry.py``: no OCR here).
    Screenshots: artifacts/viewer.png (running), artifacts/viewer-fault.png."""
    from playwright.sync_api import Error as PlaywrightError
    from playwright.sync_api import sync_playwright

    grpc, web = free_port(), free_port()
    # SCHED_FIFO (granted to root; else a warning) keeps the loop on time while software
    # rendering in chromium takes both cores
    cfg = write_config(tmp_path, grpc, "[loop]\nsched_fifo = true\n")
    cfg.write_text(cfg.read_text().replace("[telemetry]\n", "[telemetry]\nrecord = false\n"))
    home = tmp_path / "home"
    home.mkdir()
    daemon = subprocess.Popen(_cli("run", "--config", str(cfg), "--clock", "real",
                                   "--duration", "600", "--quiet"),
                              cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
    view = subprocess.Popen(_cli("view", "--grpc-port", str(grpc), "--port", str(web),
                                 "--state-dir", str(tmp_path / "viewer-home")),
                            cwd=tmp_path, env=_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    shot, fault_shot = tmp_path / "shot.png", tmp_path / "fault.png"
    ARTIFACTS.mkdir(exist_ok=True)
    s = build_session(with_overrides(Config(), {"hal.sim.fault": "nan",
                                                "hal.sim.fault_after_s": 0.5}), "virtual", 3.0)
    Telemetry(s, record_path=tmp_path / "fault.rrd", grpc=False, mode="thread").start()
    s.run()
    fweb, fgrpc = free_port(), free_port()
    fview = subprocess.Popen(_cli("view", "--rrd", str(tmp_path / "fault.rrd"), "--port",
                                  str(fweb), "--serve-grpc-port", str(fgrpc), "--state-dir",
                                  str(tmp_path / "fault-home")),
                             cwd=tmp_path, env=_env(), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, text=True)
    try:
        assert daemon.stdout is not None and view.stdout is not None
        dout, vout = LineReader(daemon.stdout), LineReader(view.stdout)
        dout.wait_for("live view rerun+http", 60)
        url = vout.wait_for("maglev-rt view: open ", 30).split("open ", 1)[1].strip()
        assert url == open_url(web, f"rerun+http://127.0.0.1:{grpc}/proxy")
        assert_loopback_only(listening_sockets(descendants(daemon.pid) + descendants(view.pid)))
        with sync_playwright() as pw:
            try:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                             env={**os.environ, "HOME": str(home)},
                                             timeout=60_000)
            except PlaywrightError as e:
                pytest.skip(f"chromium cannot be launched here: {e}")
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(url, timeout=60_000)
                counts: dict[str, int] = {}
                end = time.monotonic() + 150
                while time.monotonic() < end:
                    time.sleep(3)
                    page.screenshot(path=str(shot))
                    counts = {e: _colour_pixels(shot, STYLE[e][0][0]) for e in MUST_SEE}
                    counts["running"] = _colour_pixels(shot, STATE_COLORS[RUNNING])
                    # each series' legend dot (~40 px) plus its line
                    if all(c >= 40 for c in counts.values()) and \
                            counts["/plot/y"] + counts["/timing/lateness_us"] >= 200:
                        break
                else:
                    raise AssertionError(f"plot panels not visible after 150 s: colour "
                                         f"pixels {counts}; see {shot}")
                time.sleep(2)  # one more frame of data for the artifact
                page.screenshot(path=str(shot))
                shutil.copy(shot, ARTIFACTS / "viewer.png")
                bands = _bands(_long_rows(shot, ENVELOPE_COLOR, 150))
                assert len(bands) == 2, f"envelope lines: {bands}; see {shot}"
                (top, _), (_, bottom) = bands
                y_rows = [r for r in _long_rows(shot, STYLE["/plot/y"][0][0], 3)
                          if bands[0][1] < r < bands[1][0]]
                assert y_rows, f"no gap line between the envelope lines; see {shot}"
                assert 40 < bottom - top < 600, bands
                name_width = _text_width(shot, STATUS_BOX)
                assert 0.03 < name_width < 0.3, (name_width, shot)  # "running", big
                # a fault: its recording served by `view --rrd` (a live daemon ends at a
                # fault, before a software-rendered viewer has caught up)
                page.goto(open_url(fweb, f"rerun+http://127.0.0.1:{fgrpc}/proxy"),
                          timeout=60_000)
                end = time.monotonic() + 120
                seen: dict[str, int] = {}
                while time.monotonic() < end:
                    time.sleep(3)
                    page.screenshot(path=str(fault_shot))
                    seen = {n: _colour_pixels(fault_shot, STATE_COLORS[c])
                            for n, c in (("ramp_down", RAMP_DOWN), ("safe", SAFE))}
                    if all(v >= 20 for v in seen.values()) and \
                            _text_width(fault_shot, STATUS_BOX) > 0.6:
                        break
                else:
                    raise AssertionError(f"fault not shown: state pixels {seen}, status text "
                                         f"width {_text_width(fault_shot, STATUS_BOX):.2f}; "
                                         f"see {fault_shot}")
                shutil.copy(fault_shot, ARTIFACTS / "viewer-fault.png")
            finally:
                browser.close()
    finally:
        rc_view = _stop(view)
        _stop(fview)
        rc_daemon = _stop(daemon, signal.SIGINT, 60)
    assert rc_view == 0, "".join(vout.lines)
    assert rc_daemon == 0, "".join(dout.lines)
    assert "rows sent" in "".join(dout.lines)
