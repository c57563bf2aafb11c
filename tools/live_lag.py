"""How far the live view lags the rig, and what the viewer costs the loop, per setup:
``python -m tools.live_lag [--setup none,native,web,remote] [--duration 15] [--table]``.

For each setup, ``maglev-rt run`` (real clock, simulated rig, live gRPC on a free loopback
port, ``--stats-json``) runs with:

- ``none``: no viewer (the loop's own figures);
- ``native``: Rerun's native viewer on the rig PC, as ``maglev-rt view --native`` starts it
  (nice 10, ``SCHED_BATCH``), rendering headless in software
  (:class:`rerun.experimental.ViewerClient`, ``apt-get install mesa-vulkan-drivers``);
- ``web``: ``maglev-rt view`` and headless Chromium (Playwright, software rendering, normal
  priority: a browser the operator opened) on the rig PC, plus the native probe (below);
- ``remote``: the recommended setup, the viewer on another machine through an SSH tunnel:
  here a TCP forwarder on loopback stands in for the tunnel and the native viewer runs
  under ``SCHED_IDLE`` at nice 19, standing in for another machine's CPU (it gets only what
  the rig's processes leave: its lag on a busy machine is an upper bound).

The lag: every ``--interval`` the daemon's newest ``t_s`` (a ``status`` request) minus the
end of the native viewer's ``t`` timeline, corrected for the queries' time; the first
``--settle`` seconds (the viewer catching up with the history) are left out. The loop's
cost: ``skipped_periods`` and the ``cycle_us`` and ``lateness_us`` p99 of the run's stats.
``--table`` prints the README's markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np

from maglev_rt.config import Config, config_to_toml, with_overrides


def _daemon_t(sock: Path) -> float | None:
    """``t_s`` of the daemon's newest cycle (a status request on its control socket)."""
    from maglev_rt.services.control_client import ControlSocketError, request

    try:
        st = request(sock, {"cmd": "status"}).get("status", {})
    except ControlSocketError:
        return None
    return float(st["t_s"]) if st.get("t_s") is not None else None


def _viewer_t(client: Any) -> float | None:
    """The newest time the viewer shows, s; ``None`` when it does not answer in time (a
    busy viewer: that sample is missed, as its lag is unknown)."""
    try:
        state = client.get_state()
    except TimeoutError:
        return None
    for rec in state.recordings:
        if "maglev_rt" not in rec.store_id:
            continue
        for tl in rec.timelines:
            if tl.name == "t" and tl.end is not None:
                return float(tl.end) * 1e-9
    return None


SETUPS = ("none", "native", "web", "remote")


def _children(pid: int) -> list[int]:
    """Every process below ``pid`` (``/proc/*/stat``)."""
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _demote(pids: list[int], nice: int, policy: int) -> None:
    """Every thread of ``pids`` at ``nice`` under ``policy`` (best effort)."""
    for pid in pids:
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except OSError:
            continue
        for tid in tids:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(tid, policy, os.sched_param(0))
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, tid, nice)


def _forwarder(port: int) -> tuple[int, Callable[[], None]]:
    """A loopback TCP forwarder to ``port`` (what ``ssh -L`` does); its port and a stop."""
    lsock = socket.socket()
    lsock.bind(("127.0.0.1", 0))
    lsock.listen()
    stop = threading.Event()

    def pump(a: socket.socket, b: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := a.recv(65536):
                b.sendall(data)
        with contextlib.suppress(OSError):
            b.shutdown(socket.SHUT_WR)

    def serve() -> None:
        lsock.settimeout(0.2)
        while not stop.is_set():
            try:
                c, _ = lsock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            u = socket.create_connection(("127.0.0.1", port))
            for x, y in ((c, u), (u, c)):
                threading.Thread(target=pump, args=(x, y), daemon=True).start()

    threading.Thread(target=serve, daemon=True).start()

    def close() -> None:
        stop.set()
        lsock.close()
    return int(lsock.getsockname()[1]), close


def _browser(url: str, home: Path) -> Callable[[], None]:
    """Headless Chromium (Playwright) showing ``url``; returns its close."""
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path="/usr/bin/chromium", env={**os.environ,
                           "HOME": str(home)}, args=["--no-sandbox", "--use-angle=swiftshader",
                                                     "--enable-unsafe-swiftshader"])
    page = b.new_page(viewport={"width": 1600, "height": 1000})
    page.goto(url, timeout=60_000)

    def close() -> None:
        b.close()
        pw.stop()
    return close


def measure(duration_s: float, interval_s: float, settle_s: float, join_after_s: float = 0.0,
            overrides: dict[str, Any] | None = None, setup: str = "native") -> dict[str, Any]:
    """Run the daemon with the ``setup``'s viewer; returns the lag samples, their statistics
    and the loop's (``loop``: skipped periods, cycle and lateness p99, us).

    ``overrides``: dotted config keys -> values, over the tool's own."""
    from rerun.experimental import ViewerClient

    from maglev_rt.services.telemetry import free_port
    from maglev_rt.services.telemetry_writer import live_url
    from maglev_rt.services.viewer import open_url, rerun_binary, viewer_env

    with tempfile.TemporaryDirectory(prefix="maglev-lag-") as tmp:
        d = Path(tmp)
        port, viewer_port = free_port(), free_port()
        cfg = d / "cfg.toml"
        cfg.write_text(config_to_toml(with_overrides(Config(), {
            "control.socket_path": str(d / "ctl.sock"), "telemetry.grpc_port": port,
            "telemetry.record": False, **(overrides or {})})))
        (d / "home").mkdir()
        env = viewer_env(d / "home")
        client: Any = None
        closers: list[Callable[[], None]] = []
        if setup != "none":
            before = set(_children(os.getpid()))
            with mock.patch.dict(os.environ, {k: env[k] for k in (
                    "HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME", "RUST_LOG",
                    "NO_COLOR") if k in env}):
                client = ViewerClient.spawn(headless=True, port=viewer_port,
                                            hide_welcome_screen=True,
                                            executable_path=str(rerun_binary()))
            probe = [p for p in _children(os.getpid()) if p not in before]
            if setup == "remote":
                _demote(probe, 19, os.SCHED_IDLE)
            else:  # as `maglev-rt view --native` starts it
                _demote(probe, 10, os.SCHED_BATCH)
        stats = d / "stats.json"
        daemon = subprocess.Popen(
            [sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg), "--duration",
             str(duration_s + settle_s + join_after_s + 5), "--quiet", "--stats-json",
             str(stats)], cwd=d, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        samples: list[tuple[float, float]] = []
        try:
            t_end = time.monotonic() + 60
            while _daemon_t(d / "ctl.sock") is None:
                if time.monotonic() > t_end or daemon.poll() is not None:
                    raise RuntimeError("the daemon did not start")
                time.sleep(0.2)
            time.sleep(join_after_s)  # a viewer that joins a running daemon late
            url = live_url("127.0.0.1", port)
            if setup == "remote":
                tport, close = _forwarder(port)
                closers.append(close)
                url = live_url("127.0.0.1", tport)
            if setup == "web":
                web = free_port()
                view = subprocess.Popen(
                    [sys.executable, "-m", "maglev_rt.cli", "view", "--grpc-port", str(port),
                     "--port", str(web), "--state-dir", str(d / "web-home")],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

                def stop_view() -> None:
                    view.terminate()
                    view.wait(20)
                closers.append(stop_view)
                time.sleep(2)
                closers.append(_browser(open_url(web, url), d / "home"))
            for _ in range(100 if client is not None else 0):  # the viewer may be starting
                try:
                    client.open(url)
                    break
                except ConnectionError:
                    time.sleep(0.2)
            t0 = time.monotonic()
            while time.monotonic() - t0 < duration_s + settle_s:
                q0 = time.monotonic()
                td = _daemon_t(d / "ctl.sock")
                q1 = time.monotonic()
                tv = _viewer_t(client) if client is not None else None
                q2 = time.monotonic()
                if td is not None and tv is not None:
                    # the daemon's time at the moment of the viewer query
                    lag = td + (q2 + q1) / 2 - (q1 + q0) / 2 - tv
                    samples.append((q2 - t0, lag))
                time.sleep(interval_s)
        finally:
            subprocess.run([sys.executable, "-m", "maglev_rt.cli", "ctl", "--config", str(cfg),
                            "stop"], capture_output=True, timeout=20)
            try:
                daemon.wait(30)
            except subprocess.TimeoutExpired:
                daemon.kill()
            for close in reversed(closers):
                with contextlib.suppress(Exception):
                    close()
            if client is not None:
                client.quit()
        run = json.loads(stats.read_text()) if stats.exists() else {}

    def lag_stats(a: list[float]) -> dict[str, float]:
        return {"median_s": float(np.median(a)), "p95_s": float(np.percentile(a, 95)),
                "max_s": float(np.max(a)), "n": len(a)} if a else {}

    loop = {"skipped_periods": run.get("skipped_periods"),
            "cycle_p99_us": run.get("cycle_us", {}).get("p99"),
            "lateness_p99_us": run.get("lateness_us", {}).get("p99"),
            "dropped_rows": run.get("telemetry", {}).get("dropped_rows")}
    return {"setup": setup, "steady": lag_stats([lag for t, lag in samples if t >= settle_s]),
            "settling": lag_stats([lag for t, lag in samples if t < settle_s]),
            "samples": samples, "loop": loop}


def table(results: list[dict[str, Any]], load: str) -> str:
    """The README's markdown table of :func:`measure` results."""
    rows = ["| setup | load | live lag median / p95 / max (ms) | skipped periods | cycle p99 "
            "(us) | lateness p99 (us) |", "|---|---|---|---|---|---|"]
    for r in results:
        s, lp = r["steady"], r["loop"]
        lag = (f"{s['median_s'] * 1e3:.0f} / {s['p95_s'] * 1e3:.0f} / {s['max_s'] * 1e3:.0f}"
               if s else "-")
        fmt = (lambda v: "?" if v is None else f"{v:.0f}")  # noqa: E731
        rows.append(f"| {r['setup']} | {load} | {lag} | {lp['skipped_periods']} | "
                    f"{fmt(lp['cycle_p99_us'])} | {fmt(lp['lateness_p99_us'])} |")
    return "\n".join(rows)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.live_lag", description=__doc__.split(
        "\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="measured seconds")
    ap.add_argument("--interval", type=float, default=0.25, help="seconds between samples")
    ap.add_argument("--settle", type=float, default=3.0, help="seconds left out at first")
    ap.add_argument("--join-after", type=float, default=0.0, metavar="S",
                    help="open the live view S seconds after the daemon started")
    ap.add_argument("--samples", action="store_true", help="print every sample")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="extra config, e.g. telemetry.drain_interval_s=0.2 (TOML value)")
    ap.add_argument("--setup", default="native", help="comma-separated setups of "
                    f"{', '.join(SETUPS)} (default native); each is one run")
    ap.add_argument("--table", action="store_true", help="print the README's table")
    ap.add_argument("--load", default="", help="the load column of the table (default: "
                    "the 1-minute load average at the start)")
    a = ap.parse_args(list(argv) if argv is not None else None)
    setups = [x.strip() for x in a.setup.split(",") if x.strip()]
    bad = [x for x in setups if x not in SETUPS]
    if bad:
        print(f"live_lag: unknown setup {', '.join(bad)} (known: {', '.join(SETUPS)})",
              file=sys.stderr)
        return 2
    load = a.load or f"load {os.getloadavg()[0]:.1f}"
    overrides = {k: tomllib.loads(f"v = {v}")["v"] for k, v in (x.split("=", 1) for x in a.set)}
    results = []
    for setup in setups:
        res = measure(a.duration, a.interval, a.settle, a.join_after, overrides, setup)
        results.append(res)
        if a.samples:
            for t, lag in res["samples"]:
                print(f"{setup}: {t:7.2f} s after opening: lag {lag * 1e3:8.0f} ms")
        for name in ("settling", "steady"):
            s = res[name]
            if s:
                print(f"{setup}: {name}: lag median {s['median_s'] * 1e3:.0f} ms, p95 "
                      f"{s['p95_s'] * 1e3:.0f} ms, max {s['max_s'] * 1e3:.0f} ms "
                      f"({s['n']} samples)")
        print(f"{setup}: loop {res['loop']}", flush=True)
    if a.table:
        print(table(results, load))
    return 0 if all(r["steady"] or r["setup"] == "none" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
