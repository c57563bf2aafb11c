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

- ``--connect HOST[:PORT]``: the daemon's stream elsewhere (normally the local end of an
  SSH tunnel to the rig PC: README, "Watching it from another machine");
- ``--native``: Rerun's native viewer instead of the web viewer.

Every problem (bad arguments, a busy port, an unreadable recording) is one line, exit 2,
before any URL is printed; ``--port 0`` picks a free port and the URL names it. The child
runs below the loop (``--nice``, default 10, with ``SCHED_BATCH``), with ``NO_COLOR`` when
our stderr is not a terminal and Rerun's log at ``warn`` unless ``RUST_LOG`` says otherwise.
SIGINT/SIGTERM are forwarded to the child, whose exit status becomes ours. The child runs
with ``HOME`` and the XDG directories pointed at a private state directory in which
``rerun analytics disable`` has been run, so it sends no usage analytics and leaves the
user's own Rerun settings alone.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import FrameType

DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
#: The viewer's nice value by default (``--nice``): below the loop on the rig PC.
DEFAULT_NICE = 10


class ViewerError(RuntimeError):
    """The viewer could not be started (binary missing, bad arguments)."""


def rerun_binary() -> Path:
    """The ``rerun`` executable inside the installed wheel (not the ``bin/rerun`` wrapper)."""
    import rerun_cli

    exe = Path(rerun_cli.__file__).resolve().parent / "rerun"
    if not exe.is_file() or not os.access(exe, os.X_OK):
        raise ViewerError(f"the rerun binary is missing from the rerun-sdk wheel ({exe})")
    return exe


def quiet_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) for a Rerun child whose stderr is ours: its log at
    ``RUST_LOG=warn`` unless the user set ``RUST_LOG``, and ``NO_COLOR=1`` unless our
    stderr is a terminal (Rerun colours its log lines even into a pipe or the journal)."""
    out = dict(os.environ if env is None else env)
    out.setdefault("RUST_LOG", "warn")
    if not _stderr_is_tty():
        out["NO_COLOR"] = "1"
    return out


def _stderr_is_tty() -> bool:
    try:
        return os.isatty(sys.stderr.fileno())
    except (AttributeError, OSError, ValueError):
        return False


def viewer_env(state_dir: str | Path) -> dict[str, str]:
    """This process's environment (:func:`quiet_env`) with ``HOME`` and the XDG directories
    in ``state_dir``."""
    d = Path(state_dir)
    return {**quiet_env(), "HOME": str(d), "XDG_CONFIG_HOME": str(d / ".config"),
            "XDG_DATA_HOME": str(d / ".local" / "share"), "XDG_CACHE_HOME": str(d / ".cache")}


def port_error(port: int, what: str, option: str) -> str | None:
    """Why ``127.0.0.1:port`` cannot be listened on (``None``: it can)."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            return (f"cannot listen on 127.0.0.1:{port} for {what} ({e.strerror}): another "
                    f"viewer may hold it; choose another with {option} (0 picks a free one)")
    return None


def lower_priority(nice: int) -> Callable[[], None]:
    """A ``preexec_fn`` putting the viewer below the loop: ``nice`` added to its nice value
    and, for any ``nice > 0``, ``SCHED_BATCH`` (never ``SCHED_IDLE``: that gets no CPU at
    all while two busy processes hold the cores). The loop's own SCHED_FIFO, where
    permitted, preempts both."""
    def apply() -> None:
        if nice > 0:
            with contextlib.suppress(OSError):
                os.nice(nice)
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    return apply


def connect_url(target: str) -> str:
    """``--connect HOST[:PORT]`` as the daemon's gRPC URL (port default 9876: an SSH tunnel's
    local end, ``ssh -L 9876:127.0.0.1:9876 rig``, is ``--connect 127.0.0.1``)."""
    from maglev_rt.services.telemetry_writer import live_url

    if target.startswith("rerun"):
        return target
    if target.startswith("["):  # [IPv6]:PORT or [IPv6]
        host, _, port = target[1:].partition("]")
        port = port.removeprefix(":")
    elif target.count(":") == 1:
        host, _, port = target.partition(":")
    else:  # a host name, an IPv4 address or a bare IPv6 address
        host, port = target, ""
    host = host.strip("[]") or "127.0.0.1"
    try:
        p = int(port) if port else DEFAULT_GRPC_PORT
    except ValueError:
        raise ViewerError(f"--connect {target}: the port must be a number") from None
    if not 0 < p < 65536:
        raise ViewerError(f"--connect {target}: the port must be in 1..65535")
    return live_url(host, p)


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
        "open; or open the native viewer (--native). Ctrl-C stops it. On the rig PC it runs "
        "below the loop (--nice).")
    p.add_argument("--rrd", metavar="FILE", help="serve this recording instead of the live "
                   "stream")
    p.add_argument("--connect", metavar="HOST[:PORT]", help="the daemon's gRPC stream at "
                   f"HOST:PORT (default port {DEFAULT_GRPC_PORT}); from another machine, "
                   "the local end of an SSH tunnel: ssh -L 9876:127.0.0.1:9876 rig, then "
                   "--connect 127.0.0.1")
    p.add_argument("--native", action="store_true", help="open Rerun's native viewer on the "
                   "stream (or --rrd) instead of serving the web viewer")
    p.add_argument("--port", type=int, default=DEFAULT_WEB_PORT,
                   help=f"HTTP port of the web viewer (default {DEFAULT_WEB_PORT}; 0: a free "
                   "one, printed)")
    p.add_argument("--grpc-port", type=int, metavar="PORT",
                   help="the daemon's live gRPC port (default: telemetry.grpc_port of the "
                   "config, 9876)")
    p.add_argument("--url", help="the daemon's gRPC URL, if not on this machine's loopback "
                   "(default rerun+http://127.0.0.1:GRPC_PORT/proxy)")
    p.add_argument("--config", metavar="PATH", help="configuration file to take the gRPC "
                   "port from (default: ./config.toml if present, else the built-in defaults)")
    p.add_argument("--serve-grpc-port", type=int, default=0, metavar="PORT",
                   help="with --rrd: the loopback gRPC port serving the file (default: free)")
    p.add_argument("--nice", type=int, default=DEFAULT_NICE, metavar="N",
                   help=f"run the viewer at nice N under SCHED_BATCH (default {DEFAULT_NICE}: "
                   "below the loop; 0: the normal priority)")
    p.add_argument("--state-dir", metavar="DIR", help="the viewer's HOME (analytics "
                   "settings; default: a temporary directory removed on exit)")
    return p


def _daemon_url(args: argparse.Namespace) -> str:
    from maglev_rt.config import ConfigError, load_config
    from maglev_rt.services.telemetry_writer import live_url

    if args.connect:
        return connect_url(str(args.connect))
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


def _command(args: argparse.Namespace, exe: Path) -> tuple[list[str], str, str]:
    """The rerun command, the URL to print and what is viewed; every problem is a
    :class:`ViewerError` (before anything is started or printed)."""
    from maglev_rt.services.telemetry_writer import free_port, live_url

    problems = []
    if args.connect and args.url:
        problems.append("--connect and --url name the same thing: give one")
    if args.rrd is not None and (args.connect or args.url):
        problems.append("--rrd serves a file: it takes no --connect or --url")
    if not 0 <= args.port < 65536:
        problems.append(f"--port {args.port}: must be in 0..65535")
    if args.nice < 0:
        problems.append(f"--nice {args.nice}: must be >= 0 (a viewer never outranks the loop)")
    if problems:
        raise ViewerError("; ".join(problems))
    if args.rrd is not None:
        from maglev_rt.services.rrd_files import RecordingError, check_rrd, not_a_file, run_files

        rrd = Path(args.rrd)
        if not rrd.is_file():
            raise ViewerError(f"--rrd {rrd}: {not_a_file(rrd)}")
        files = run_files(rrd)
        try:
            for f in files:
                check_rrd(f)
        except RecordingError as e:
            raise ViewerError(f"--rrd {e}; not serving it") from e
        what = f"the recording {args.rrd}"
        if args.native:
            return [str(exe), *map(str, files)], "", what
        grpc_port = args.serve_grpc_port or free_port()
        if (err := port_error(grpc_port, "the recording's gRPC server", "--serve-grpc-port")):
            raise ViewerError(err)
        grpc_url = live_url("127.0.0.1", grpc_port)
        tail = ["--port", str(grpc_port), *map(str, files)]  # the files, served on it
    else:
        grpc_url = _daemon_url(args)
        what = grpc_url
        if args.native:
            return [str(exe), grpc_url], "", what
        tail = [grpc_url]
    web_port = args.port or free_port()  # 0: a free port, and the URL names it
    if (err := port_error(web_port, "the web viewer", "--port")):
        raise ViewerError(err)
    cmd = [str(exe), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
           str(web_port), *tail]
    return cmd, open_url(web_port, grpc_url), what


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``maglev-rt view``; returns the viewer's exit status (2: bad
    arguments, a busy port or an unreadable recording, said before anything starts)."""
    args = _parser().parse_args(list(argv) if argv is not None else None)
    saved = dict(os.environ)
    os.environ.update(quiet_env())  # Rerun's bindings log here too (reading --rrd)
    try:
        exe = rerun_binary()
        cmd, url, what = _command(args, exe)
    except ViewerError as e:
        print(f"maglev-rt view: {e}", file=sys.stderr)
        return 2
    finally:
        os.environ.clear()
        os.environ.update(saved)
    with tempfile.TemporaryDirectory(prefix="maglev-rt-view-") as tmp:
        state = Path(args.state_dir) if args.state_dir else Path(tmp)
        state.mkdir(parents=True, exist_ok=True)
        env = viewer_env(state)
        disable_analytics(exe, env)
        return _run_child(cmd, env, url, what, args.nice)


def _run_child(cmd: list[str], env: dict[str, str], url: str, what: str, nice: int) -> int:
    """Start the viewer (below the loop: :func:`lower_priority`), print the URL, forward
    SIGINT/SIGTERM, return its status."""
    child = subprocess.Popen(cmd, env=env, preexec_fn=lower_priority(nice))

    def forward(signum: int, frame: FrameType | None) -> None:
        if child.poll() is None:
            child.send_signal(signum)

    old = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if url:
            print(f"maglev-rt view: serving the web viewer for {what}\n"
                  f"maglev-rt view: open {url}", flush=True)
        else:
            print(f"maglev-rt view: native viewer on {what}", flush=True)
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
