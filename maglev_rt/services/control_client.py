"""The control socket's client side: :func:`request` and the ``maglev-rt ctl`` command.

The server is :mod:`maglev_rt.services.control_server` (the client does not import it).
:func:`request` sends one message and returns the reply, or raises a
:class:`ControlSocketError` (an :class:`OSError`, shared with the server, so it lives here);
:func:`ctl_main` is the CLI and :func:`format_status` its status table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

EXIT_OK, EXIT_REFUSED, EXIT_USAGE, EXIT_NO_DAEMON = 0, 1, 2, 3
SOCKET_NAME = "ctl.sock"
_MAX_REPLY_BYTES = 1 << 20  # a reply longer than this is a protocol error


class ControlSocketError(OSError):
    """Base of the control socket's errors, client and server (an :class:`OSError`)."""


class NoDaemonError(ControlSocketError, ConnectionError):
    """No daemon is listening on the socket path."""


class DaemonSocketMissingError(NoDaemonError, FileNotFoundError):
    """The socket file does not exist."""


class DaemonNotListeningError(NoDaemonError, ConnectionRefusedError):
    """The socket file exists but nothing listens on it (a stale file)."""


class DaemonTimeoutError(ControlSocketError, TimeoutError):
    """The daemon did not answer in time."""


class ControlProtocolError(ControlSocketError):
    """The daemon's reply was missing, too long or not a JSON object."""


class SocketOwnerError(ControlSocketError, PermissionError):
    """The socket (or its private directory) belongs to another user: not our daemon."""


def default_socket_dir() -> str:
    """The private directory of the default control socket (``control.socket_path = ""``).

    ``$XDG_RUNTIME_DIR/maglev-rt`` when ``XDG_RUNTIME_DIR`` is set (a desktop or
    ``systemd --user`` session); else ``/run/maglev-rt`` for root (a system service); else
    ``/tmp/maglev-rt-<uid>``. The daemon creates it with mode 0700 and refuses one that
    another user owns or that others can enter.
    """
    xdg = os.environ.get("XDG_RUNTIME_DIR", "")
    if xdg and os.path.isabs(xdg):
        return os.path.join(xdg, "maglev-rt")
    return "/run/maglev-rt" if os.geteuid() == 0 else f"/tmp/maglev-rt-{os.geteuid()}"


def resolve_socket_path(configured: str) -> str:
    """``control.socket_path``, or ``default_socket_dir()/ctl.sock`` when it is ``""``."""
    return configured or os.path.join(default_socket_dir(), SOCKET_NAME)


def check_owner(path: str) -> None:
    """Refuse a socket that neither we nor root own (another user's impostor).

    Raises
    ------
    DaemonSocketMissingError : no such file.
    SocketOwnerError : owned by another user.
    """
    try:
        st = os.stat(path)
    except FileNotFoundError as exc:
        raise DaemonSocketMissingError(
            f"no maglev-rt daemon listening on {path} (no socket file)") from exc
    except OSError:
        return  # connect() reports it with its own message
    me = os.geteuid()
    if st.st_uid not in (me, 0):
        raise SocketOwnerError(
            f"control socket {path} is owned by uid {st.st_uid}, not by you (uid {me}) or "
            "root: refusing to talk to it (another user's process may be impersonating "
            "the daemon); use the daemon's own socket (--socket, control.socket_path)")


def request(path: str | Path, message: dict[str, Any], timeout_s: float = 2.0) -> dict[str, Any]:
    """Send one request to the daemon and return its reply.

    Parameters
    ----------
    path : str or Path
        The daemon's control socket.
    message : dict
        The request, e.g. ``{"cmd": "setpoint", "r_v": 0.5}``.
    timeout_s : float
        Deadline for the whole exchange (connect, send, reply).

    Returns
    -------
    dict
        The reply object (``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``).

    Raises
    ------
    DaemonSocketMissingError, DaemonNotListeningError
        No daemon (:class:`NoDaemonError`; also FileNotFoundError / ConnectionRefusedError).
    DaemonTimeoutError
        No complete reply within ``timeout_s``.
    ControlProtocolError
        The connection closed without a reply, or the reply is not a JSON object.
    SocketOwnerError
        The socket file belongs to another user (checked before anything is sent).
    ControlSocketError
        Any other failure to connect (permission denied, path too long, ...).
    """
    p = os.fspath(path)
    check_owner(p)
    deadline = time.monotonic() + timeout_s
    no_reply = f"no reply from the maglev-rt daemon on {p}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        _connect(sock, p, deadline, timeout_s)
        try:
            sock.settimeout(_left(deadline, timeout_s, f"maglev-rt daemon on {p} did not"
                                  " take the request"))
            # The daemon may answer and close before taking the whole request (a
            # rejection, an over-long line): its reply is still there to read.
            with contextlib.suppress(BrokenPipeError, ConnectionResetError):
                sock.sendall((json.dumps(message) + "\n").encode("utf-8"))
        except TimeoutError as exc:
            raise DaemonTimeoutError(f"maglev-rt daemon on {p} did not take the request"
                                     f" within {timeout_s:g} s") from exc
        buf = bytearray()
        while b"\n" not in buf:
            sock.settimeout(_left(deadline, timeout_s, no_reply))
            try:
                chunk = sock.recv(65536)
            except TimeoutError as exc:
                raise DaemonTimeoutError(f"{no_reply} within {timeout_s:g} s") from exc
            except OSError as exc:
                raise ControlProtocolError(f"connection to {p} failed: {exc}") from exc
            if not chunk:
                raise ControlProtocolError(
                    f"the maglev-rt daemon on {p} closed the connection without a reply")
            buf += chunk
            if len(buf) > _MAX_REPLY_BYTES:
                raise ControlProtocolError(f"reply from {p} longer than {_MAX_REPLY_BYTES}"
                                           " bytes")
    line = bytes(buf[:buf.index(b"\n")])
    try:
        reply = json.loads(line)
    except ValueError as exc:
        raise ControlProtocolError(f"reply from {p} is not valid JSON: {exc}") from exc
    if not isinstance(reply, dict):
        raise ControlProtocolError(f"reply from {p} is not a JSON object: {line[:80]!r}")
    return reply


def _left(deadline: float, timeout_s: float, what: str) -> float:
    """Seconds left before the deadline; past it, ``what`` did not happen in time."""
    remaining = deadline - time.monotonic()
    if remaining <= 0:
        raise DaemonTimeoutError(f"{what} within {timeout_s:g} s")
    return remaining


def _connect(sock: socket.socket, p: str, deadline: float, timeout_s: float) -> None:
    """Connect, retrying while the daemon's backlog is full (EAGAIN) until the deadline."""
    late = f"maglev-rt daemon on {p} did not accept"
    while True:
        sock.settimeout(_left(deadline, timeout_s, late))
        try:
            sock.connect(p)
            return
        except BlockingIOError:  # the backlog is full: wait for room
            time.sleep(0.005)
        except FileNotFoundError as exc:
            raise DaemonSocketMissingError(
                f"no maglev-rt daemon listening on {p} (no socket file)") from exc
        except ConnectionRefusedError as exc:
            raise DaemonNotListeningError(
                f"no maglev-rt daemon listening on {p} (stale socket file)") from exc
        except TimeoutError as exc:
            raise DaemonTimeoutError(f"{late} within {timeout_s:g} s") from exc
        except PermissionError as exc:
            raise ControlSocketError(
                f"permission denied connecting to {p} (mode 0600: run as the daemon's user)"
            ) from exc
        except OSError as exc:
            raise ControlSocketError(f"cannot connect to {p}: {exc}") from exc


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
    return v


def _ctl_parser() -> argparse.ArgumentParser:
    def options(p: argparse.ArgumentParser, after: bool) -> None:
        def d(v: Any) -> Any:  # after the command: no default, or it would override
            return argparse.SUPPRESS if after else v
        p.add_argument("--json", action="store_true", default=d(False),
                       help="print the daemon's reply as JSON")
        p.add_argument("--timeout", type=_positive_float, default=d(2.0), metavar="S",
                       help="seconds to wait for the daemon (default 2)")
        p.add_argument("--socket", default=d(None), metavar="PATH",
                       help="control socket path (default: control.socket_path, else "
                       "$XDG_RUNTIME_DIR/maglev-rt/ctl.sock, /run/maglev-rt/ctl.sock as root, "
                       "/tmp/maglev-rt-UID/ctl.sock)")

    common = argparse.ArgumentParser(add_help=False)
    options(common, True)  # the options also after the command
    parser = argparse.ArgumentParser(
        prog="maglev-rt ctl", description="Command a running maglev-rt daemon.",
        epilog="exit status: 0 ok, 1 refused by the daemon, 2 usage error (or a refused "
               "set/get), 3 no daemon (or no reply)")
    options(parser, False)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser("status", parents=[common], help="print the daemon's status")
    sp = sub.add_parser("setpoint", parents=[common], help="set the reference r (V)")
    sp.add_argument("value", type=_finite_float, metavar="V", help="new reference, V")
    sub.add_parser("stop", parents=[common], help="stop the daemon (safe ramp, then exit)")
    st = sub.add_parser("set", parents=[common], help="change a setting while running "
                        "(controller.rho, eta, horizons, output limits, the estimator's "
                        "noise; the daemon lists them), swapped in at a cycle boundary")
    st.add_argument("assignment", type=_assignment, metavar="KEY=VALUE",
                    help="e.g. controller.rho=20")
    gt = sub.add_parser("get", parents=[common], help="print a config key's value in force")
    gt.add_argument("key", metavar="KEY", help="e.g. controller.rho")
    return parser


def _assignment(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` -> ``(key, value)``: the value an integer, a float, true/false or else
    the text itself (the daemon validates it like the config file)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip() or not raw.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, e.g. controller.rho=20, got "
                                         f"{text!r}")
    raw = raw.strip()
    value: Any = raw
    if raw.lower() in ("true", "false"):
        value = raw.lower() == "true"
    else:
        for cast in (int, float):
            try:
                value = cast(raw)
                break
            except ValueError:
                pass
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"not a finite number: {raw!r}")
    return key.strip(), value


#: What each command sends besides its name (from the parsed arguments), and what it
#: prints when accepted (``status`` prints the status table instead).
_REQUESTS: dict[str, Any] = {
    "status": lambda a: {}, "setpoint": lambda a: {"r_v": a.value}, "stop": lambda a: {},
    "set": lambda a: {"key": a.assignment[0], "value": a.assignment[1]},
    "get": lambda a: {"key": a.key}}
_ACCEPTED: dict[str, Any] = {
    "setpoint": lambda a, r: f"setpoint accepted: r = {a.value:g} V",
    "stop": lambda a, r: "stop requested",
    "set": lambda a, r: f"{r.get('key')} = {_fmt(r.get('value'))} (was {_fmt(r.get('was'))}),"
                        f" in force from cycle {r.get('cycle')}",
    "get": lambda a, r: f"{r.get('key')} = {_fmt(r.get('value'))}" + (
        f" (set at cycle {r['since_cycle']})" if r.get("since_cycle") is not None else "")}
#: Commands whose refusal is bad input (exit 2), not a daemon's "no" (exit 1).
_USAGE_REFUSALS = ("set", "get")


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return json.dumps(v) if isinstance(v, dict) else str(v)


def _flatten(d: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _flatten(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def format_status(status: dict[str, Any]) -> str:
    """Aligned ``key: value`` lines (nested keys dotted), as ``maglev-rt ctl status`` prints.

    Parameters
    ----------
    status : dict
        The ``status`` object of a status reply.

    Returns
    -------
    str
        The lines, without a final newline (empty for an empty status).
    """
    rows = list(_flatten(status))
    width = max((len(k) for k, _ in rows), default=0) + 1
    return "\n".join(f"{k + ':':<{width}} {_fmt(v)}" for k, v in rows)


def ctl_main(argv: list[str], socket_path: str) -> int:
    """``maglev-rt ctl status | setpoint V | set KEY=VALUE | get KEY | stop [--json]
    [--timeout S] [--socket PATH]``.

    Parameters
    ----------
    argv : list of str
        The arguments after ``ctl``.
    socket_path : str
        The configured control socket (``--socket`` overrides it).

    Returns
    -------
    int
        0 ok, 1 refused by the daemon (message on stderr), 2 usage error (also a ``set``
        or ``get`` the daemon refuses: a bad key or value), 3 no daemon or no usable reply.
    """
    try:
        args = _ctl_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2)
        return EXIT_OK if exc.code in (0, None) else EXIT_USAGE
    path = args.socket or resolve_socket_path(socket_path)
    try:
        reply = request(path, {"cmd": args.command, **_REQUESTS[args.command](args)},
                        timeout_s=args.timeout)
    except OSError as exc:  # ControlSocketError and anything below it
        print(f"maglev-rt ctl: {exc}", file=sys.stderr)
        return EXIT_NO_DAEMON
    ok = reply.get("ok") is True
    if args.json:
        print(json.dumps(reply, indent=2))
    elif ok and args.command in _ACCEPTED:
        print(_ACCEPTED[args.command](args, reply))
    elif ok:
        status = reply.get("status")
        text = format_status(status) if isinstance(status, dict) else _fmt(status)
        if text:
            print(text)
    if not ok:
        print(f"maglev-rt ctl: {args.command} refused: {reply.get('error', 'no reason given')}",
              file=sys.stderr)
        return EXIT_USAGE if args.command in _USAGE_REFUSALS else EXIT_REFUSED
    return EXIT_OK
