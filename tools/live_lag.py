"""How far the live view lags the rig: ``python -m tools.live_lag [--duration 20]``.

``maglev-rt run`` (real clock, simulated rig, live gRPC on a free loopback port) and a
headless native Rerun viewer (:class:`rerun.experimental.ViewerClient`, which needs a
software rasterizer: ``apt-get install mesa-vulkan-drivers``) opening its live URL. Every
``--interval`` the daemon's newest ``t_s`` (a ``status`` request) minus the end of the
viewer's ``t`` timeline, corrected for the queries' time, is one sample; the first
``--settle`` seconds (the viewer catching up with the history) are reported apart.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Sequence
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
    state = client.get_state()
    for rec in state.recordings:
        if "maglev_rt" not in rec.store_id:
            continue
        for tl in rec.timelines:
            if tl.name == "t" and tl.end is not None:
                return float(tl.end) * 1e-9
    return None


def measure(duration_s: float, interval_s: float, settle_s: float, join_after_s: float = 0.0,
            overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the daemon and the viewer; returns the lag samples and their statistics.

    ``overrides``: dotted config keys -> values, over the tool's own."""
    from rerun.experimental import ViewerClient

    from maglev_rt.services.telemetry import free_port
    from maglev_rt.services.telemetry_writer import live_url
    from maglev_rt.services.viewer import rerun_binary, viewer_env

    with tempfile.TemporaryDirectory(prefix="maglev-lag-") as tmp:
        d = Path(tmp)
        port, viewer_port = free_port(), free_port()
        cfg = d / "cfg.toml"
        cfg.write_text(config_to_toml(with_overrides(Config(), {
            "control.socket_path": str(d / "ctl.sock"), "telemetry.grpc_port": port,
            "telemetry.record": False, **(overrides or {})})))
        (d / "home").mkdir()
        env = viewer_env(d / "home")
        with mock.patch.dict(os.environ, {k: env[k] for k in (
                "HOME", "XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME")}):
            client = ViewerClient.spawn(headless=True, port=viewer_port,
                                        hide_welcome_screen=True,
                                        executable_path=str(rerun_binary()))
        daemon = subprocess.Popen(
            [sys.executable, "-m", "maglev_rt.cli", "run", "--config", str(cfg), "--duration",
             str(duration_s + settle_s + join_after_s + 5), "--quiet"], cwd=d,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        samples: list[tuple[float, float]] = []
        try:
            t_end = time.monotonic() + 60
            while _daemon_t(d / "ctl.sock") is None:
                if time.monotonic() > t_end or daemon.poll() is not None:
                    raise RuntimeError("the daemon did not start")
                time.sleep(0.2)
            time.sleep(join_after_s)  # a viewer that joins a running daemon late
            for _ in range(100):  # the viewer may still be starting
                try:
                    client.open(live_url("127.0.0.1", port))
                    break
                except ConnectionError:
                    time.sleep(0.2)
            t0 = time.monotonic()
            while time.monotonic() - t0 < duration_s + settle_s:
                q0 = time.monotonic()
                td = _daemon_t(d / "ctl.sock")
                q1 = time.monotonic()
                tv = _viewer_t(client)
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
            client.quit()
    def stats(a: list[float]) -> dict[str, float]:
        return {"median_s": float(np.median(a)), "p95_s": float(np.percentile(a, 95)),
                "max_s": float(np.max(a)), "n": len(a)} if a else {}

    return {"steady": stats([lag for t, lag in samples if t >= settle_s]),
            "settling": stats([lag for t, lag in samples if t < settle_s]), "samples": samples}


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
    a = ap.parse_args(list(argv) if argv is not None else None)
    res = measure(a.duration, a.interval, a.settle, a.join_after, {
        k: tomllib.loads(f"v = {v}")["v"] for k, v in (x.split("=", 1) for x in a.set)})
    if a.samples:
        for t, lag in res["samples"]:
            print(f"{t:7.2f} s after opening: lag {lag * 1e3:8.0f} ms")
    for name in ("settling", "steady"):
        s = res[name]
        if s:
            print(f"{name}: lag median {s['median_s'] * 1e3:.0f} ms, p95 "
                  f"{s['p95_s'] * 1e3:.0f} ms, max {s['max_s'] * 1e3:.0f} ms ({s['n']} samples)")
    return 0 if res["steady"] else 1


if __name__ == "__main__":
    sys.exit(main())
