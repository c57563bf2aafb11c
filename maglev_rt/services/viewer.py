"""``maglev-rt view``: serve Rerun's web viewer on loopback for the daemon or a recording.

Runs the ``rerun`` binary shipped in the rerun-sdk wheel (``site-packages/rerun_cli/rerun``;
the ``bin/rerun`` Python wrapper would leave it orphaned on SIGTERM) with
``--serve-web --bind 127.0.0.1``:

- live (default): the web viewer's page is served on ``--port`` (9090) and opens the
  daemon's gRPC stream ``rerun+http://127.0.0.1:GRPC_PORT/proxy`` (the browser connects to
  the daemon directly, so it must run on this machine or through an SSH tunnel of both
  ports);
- ``--rrd FILE``: the binary loads the recording (every numbered file of its run, see
  :mod:`maglev_rt.services.rrd_files`) and serves it on its own loopback gRPC port
  (``--serve-grpc-port``, default: a free one). Each file is read through first: a
  missing, truncated or corrupt one is refused with one line saying so (exit 2).

SIGINT/SIGTERM are forwarded to the child, whose exit status becomes ours. The child runs
with ``HOME`` and the XDG directories pointed at a private state directory in which
``rerun analytics disable`` has been run, so it sends no usage analytics and leaves the
user's own Rerun settings alone.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import urllib.parse
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

DEFAULT_WEB_PORT = 9090


class ViewerError(RuntimeError):
    """The viewer could not be started (binary missing, bad arguments)."""


def rerun_binary() -> Path:
    """The ``rerun`` executable inside the installed wheel (not the ``bin/rerun`` wrapper)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).resolve().parent / "rerun"
    if not exe.is_file() or not os.access(exe, os.X_OK):
        raise ViewerError(f"the rerun binary is missing from the rerun-sdk wheel ({exe})")
    return exe


def viewer_env(state_dir: str | Path) -> dict[str, str]:
    """This process's environment with ``HOME`` and the XDG directories in ``state_dir``."""
    d = Path(state_dir)
    return {**os.environ, "HOME": str(d), "XDG_CONFIG_HOME": str(d / ".config"),
            "XDG_DATA_HOME": str(d / ".local" / "share"), "XDG_CACHE_HOME": str(d / ".cache")}


def disable_analytics(exe: Path, env: dict[str, str]) -> None:
    """``rerun analytics disable`` in ``env`` (its config lives under ``HOME``)."""
    subprocess.run([str(exe), "analytics", "disable"], env=env, check=False, timeout=30,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def open_url(web_port: int, grpc_url: str) -> str:
    """The page to open: ``http://127.0.0.1:PORT/?url=<the gRPC URL, encoded>``."""
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="maglev-rt view", description="Serve Rerun's web viewer on 127.0.0.1 for the "
        "running daemon (its live gRPC stream) or for a recording, and print the URL to "
        "open. Ctrl-C stops it.")
    p.add_argument("--rrd", metavar="FILE", help="serve this recording instead of the live "
                   "stream")
    p.add_argument("--port", type=int, default=DEFAULT_WEB_PORT,
                   help=f"HTTP port of the web viewer (default {DEFAULT_WEB_PORT})")
    p.add_argument("--grpc-port", type=int, metavar="PORT",
                   help="the daemon's live gRPC port (default: telemetry.grpc_port of the "
                   "config, 9876)")
    p.add_argument("--url", help="the daemon's gRPC URL, if not on this machine's loopback "
                   "(default rerun+http://127.0.0.1:GRPC_PORT/proxy)")
    p.add_argument("--config", metavar="PATH", help="configuration file to take the gRPC "
                   "port from (default: ./config.toml if present, else the built-in defaults)")
    p.add_argument("--serve-grpc-port", type=int, default=0, metavar="PORT",
                   help="with --rrd: the loopback gRPC port serving the file (default: free)")
    p.add_argument("--state-dir", metavar="DIR", help="the viewer's HOME (analytics "
                   "settings; default: a temporary directory removed on exit)")
    return p


def _daemon_url(args: argparse.Namespace) -> str:
    from maglev_rt.config import ConfigError, load_config
    from maglev_rt.services.telemetry_writer import live_url

    if args.url:
        return str(args.url)
    if args.grpc_port is not None:
        return live_url("127.0.0.1", args.grpc_port)
    path = args.config or ("config.toml" if Path("config.toml").exists() else None)
    try:
        tc = load_config(path).telemetry
    except ConfigError as e:
        raise ViewerError(str(e)) from e
    return live_url(tc.bind_ip, tc.grpc_port)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``maglev-rt view``; returns the viewer's exit status."""
    args = _parser().parse_args(list(argv) if argv is not None else None)
    try:
        exe = rerun_binary()
        cmd = [str(exe), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
               str(args.port)]
        if args.rrd is not None:
            from maglev_rt.services.rrd_files import RecordingError, check_rrd, run_files
            from maglev_rt.services.telemetry_writer import free_port, live_url

            rrd = Path(args.rrd)
            if not rrd.is_file():
                raise ViewerError(f"--rrd {rrd}: no such file")
            files = run_files(rrd)
            try:
                for f in files:
                    check_rrd(f)
            except RecordingError as e:
                raise ViewerError(f"--rrd {e}; not serving it") from e
            grpc_port = args.serve_grpc_port or free_port()
            grpc_url = live_url("127.0.0.1", grpc_port)
            cmd += ["--port", str(grpc_port), *map(str, files)]  # the files, served on it
        else:
            grpc_url = _daemon_url(args)
            cmd.append(grpc_url)
    except ViewerError as e:
        print(f"maglev-rt view: {e}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="maglev-rt-view-") as tmp:
        state = Path(args.state_dir) if args.state_dir else Path(tmp)
        state.mkdir(parents=True, exist_ok=True)
        env = viewer_env(state)
        disable_analytics(exe, env)
        return _run_child(cmd, env, open_url(args.port, grpc_url),
                          "the recording " + str(args.rrd) if args.rrd else grpc_url)


def _run_child(cmd: list[str], env: dict[str, str], url: str, what: str) -> int:
    """Start the viewer, print the URL, forward SIGINT/SIGTERM, return its status."""
    child = subprocess.Popen(cmd, env=env)

    def forward(signum: int, frame: FrameType | None) -> None:
        if child.poll() is None:
            child.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(f"maglev-rt view: serving the web viewer for {what}\n"
              f"maglev-rt view: open {url}", flush=True)
        rc = child.wait()  # SIGINT, SIGTERM: forwarded, not raised
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if child.poll() is None:
            child.kill()
            child.wait()
    # a child ended by the signal we forwarded is a normal stop
    return 0 if rc in (-signal.SIGINT, -signal.SIGTERM) else rc


if __name__ == "__main__":
    sys.exit(main())
