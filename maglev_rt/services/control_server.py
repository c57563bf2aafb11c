"""The control socket's transport: a UNIX-domain server for `maglev-rt ctl status|setpoint|stop`.

A stream socket (mode 0600, removed on close) carrying one JSON object per line each way;
what a line means is :mod:`maglev_rt.services.control_protocol`, who sends one is
:mod:`maglev_rt.services.control_client`. Anything malformed gets an error reply and leaves
the connection usable (except an over-long line, which closes it).

:class:`ControlSocketServer` is the standard library's ``ThreadingUnixStreamServer``: each
connection on a thread of its own, so a slow, silent or non-reading client holds only its
own thread (its bounds: the class's parameters). The callbacks run on those threads, never
on the control thread, and must only read or set values (a snapshot, a validated
assignment, a flag), never take a lock the loop holds across a cycle. What the socket
leaves out, since only the daemon's uid and root can connect: ``docs/faults.md``.

:meth:`~ControlSocketServer.start` removes a stale socket file left by a dead process and
binds under ``umask(0o177)``, then ``chmod 0600``; probe, unlink and bind hold an ``flock``
on the socket's directory, so two daemons starting at once cannot both take the path.
:meth:`~ControlSocketServer.close` removes the file only if it is still the one it bound.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import socketserver
import stat
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

from maglev_rt.services.control_client import (
    ControlSocketError,
    SocketOwnerError,
    default_socket_dir,
    resolve_socket_path,
)
from maglev_rt.services.control_protocol import (
    AuditFn,
    FieldsFn,
    Peer,
    RequestHandler,
    encode,
    error_reply,
)

_log = logging.getLogger(__name__)


class SocketInUseError(ControlSocketError):
    """Another daemon, or an unknown listener, holds the socket path."""


class PathNotSocketError(ControlSocketError, FileExistsError):
    """The socket path exists and is not a socket (it is never removed)."""


class _Connection(socketserver.StreamRequestHandler):
    """One client: its request lines answered in order until it closes, idles or overflows."""

    server: _Server

    def handle(self) -> None:
        ctl, limit = self.server.ctl, self.server.ctl.max_line_bytes
        self.connection.settimeout(ctl.idle_timeout_s)  # on every blocking read and write
        pid, uid, gid = struct.unpack("3i", self.connection.getsockopt(
            socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i")))
        peer = Peer(pid, uid, gid, _comm(pid))
        with contextlib.suppress(OSError):  # reset, or a reply not taken in time: close
            while True:
                try:
                    line = self.rfile.readline(limit + 1)
                except TimeoutError:
                    self._send(error_reply(
                        f"connection idle for more than {ctl.idle_timeout_s:g} s; closing"))
                    return
                if not line.endswith(b"\n") and len(line) > limit:
                    self._send(error_reply(
                        f"request line longer than {limit} bytes; closing the connection"))
                    return
                if ctl.closed or (not line.strip() and not line.endswith(b"\n")):
                    return  # end of stream (a last request without its newline is served)
                self._send(ctl.handler.handle(line, peer))

    def _send(self, reply: dict[str, Any]) -> None:
        self.wfile.write(encode(reply))


def _comm(pid: int) -> str:
    """The process name of ``pid`` (``/proc/PID/comm``), ``""`` where it cannot be read."""
    try:
        with open(f"/proc/{pid}/comm", encoding="utf-8", errors="replace") as f:
            return f.read(64).strip()
    except OSError:
        return ""


class _Server(socketserver.ThreadingUnixStreamServer):
    """The accept loop; it admits at most ``max_connections`` at once."""

    daemon_threads = True
    block_on_close = False  # close() neither waits for a handler nor joins its own
    request_queue_size = 16

    def __init__(self, ctl: ControlSocketServer) -> None:
        super().__init__(ctl.path, _Connection, bind_and_activate=False)
        self.ctl = ctl
        self.conns: set[socket.socket] = set()
        self.lock = threading.Lock()

    def get_request(self) -> tuple[Any, Any]:
        try:
            return super().get_request()
        except OSError:  # EMFILE and the like: do not spin on a listener that stays ready
            time.sleep(0.1)
            raise

    def verify_request(self, request: Any, client_address: Any) -> bool:
        with self.lock:
            room = len(self.conns) < self.ctl.max_connections and not self.ctl.closed
            if room:
                self.conns.add(request)
        if not room:
            with contextlib.suppress(OSError):
                request.send(encode(error_reply(f"too many connections (at most "
                                                f"{self.ctl.max_connections}); try again")),
                             socket.MSG_DONTWAIT)
        return room

    def shutdown_request(self, request: Any) -> None:
        with self.lock:
            self.conns.discard(request)
        super().shutdown_request(request)

    def handle_error(self, request: Any, client_address: Any) -> None:
        _log.exception("control socket: dropping a connection after an error")


class ControlSocketServer:
    """The control socket: binds it, serves it on its own threads, removes it.

    Parameters
    ----------
    path : str or Path
        Socket path (a relative path is relative to the working directory at start);
        ``""``: ``ctl.sock`` in the private directory :func:`ensure_private_dir` makes
        (:func:`~maglev_rt.services.control_client.default_socket_dir`).
    status_fn, setpoint_fn, stop_fn, audit_fn, set_fn, get_fn : callable
        The callbacks of :class:`RequestHandler` (the last three optional).
    max_connections : int
        Simultaneous connections; one more is sent an error line and closed.
    max_line_bytes : int
        Longest request line (without its newline); longer: error reply, then close.
    idle_timeout_s : float
        Longest wait of a connection's read or write; a connection silent for this long
        is sent an error line and closed, one not taking its reply is closed.

    Notes
    -----
    ``start()`` binds and serves, ``close()`` stops, closes every connection and removes
    the socket file; ``with ControlSocketServer(...) as srv:`` does both.
    """

    def __init__(self, path: str | Path, status_fn: Callable[[], dict[str, Any]],
                 setpoint_fn: Callable[[float], str | None], stop_fn: Callable[[], None], *,
                 audit_fn: AuditFn | None = None, set_fn: FieldsFn | None = None,
                 get_fn: FieldsFn | None = None, max_connections: int = 16,
                 max_line_bytes: int = 4096, idle_timeout_s: float = 5.0) -> None:
        for name, value in (("max_connections", max_connections),
                            ("max_line_bytes", max_line_bytes),
                            ("idle_timeout_s", idle_timeout_s)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self._private = not os.fspath(path)  # "" = the default, in a private directory
        self.path = resolve_socket_path(os.fspath(path))
        self._abspath = os.path.abspath(self.path)
        self.handler = RequestHandler(status_fn, setpoint_fn, stop_fn, audit_fn, set_fn, get_fn)
        self.max_connections, self.max_line_bytes = max_connections, max_line_bytes
        self.idle_timeout_s = float(idle_timeout_s)
        self.closed = False
        self._lock = threading.Lock()
        self._server: _Server | None = None
        self._thread: threading.Thread | None = None
        self._inode: tuple[int, int] | None = None

    @property
    def serving(self) -> bool:
        """True while the accept loop runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def connections(self) -> int:
        """Connections open right now."""
        return len(self._server.conns) if self._server is not None else 0

    def start(self) -> ControlSocketServer:
        """Bind the socket (mode 0600) and start serving; returns ``self``.

        Raises
        ------
        SocketInUseError : another daemon listens on the path (or it cannot be probed).
        PathNotSocketError : the path exists and is not a socket.
        SocketOwnerError : the default socket's directory is another user's, or open.
        ControlSocketError : the socket cannot be bound or given mode 0600.
        RuntimeError : already started, or closed.
        """
        with self._lock:
            if self.closed or self._server is not None:
                raise RuntimeError(f"control socket server on {self.path} is "
                                   + ("closed" if self.closed else "already started"))
            self._abspath = os.path.abspath(self.path)  # for removal, whatever cwd does later
            if self._private:
                ensure_private_dir(os.path.dirname(self._abspath))
            server = _Server(self)
            try:
                with _dir_lock(self._abspath):
                    self._clear_stale()
                    self._bind(server)
                server.server_activate()
                self._thread = threading.Thread(target=server.serve_forever, args=(0.2,),
                                                name="maglev-rt-ctl", daemon=True)
                self._thread.start()
                self._server = server
            except BaseException:
                server.server_close()
                self._remove_socket_file()
                self._thread = None
                raise
        return self

    def close(self) -> None:
        """Stop serving, close every connection, remove the socket file (idempotent; safe
        from a callback, whose reply still goes out)."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
        if self._server is not None:
            self._server.shutdown()  # waits for the accept loop (its poll: at most 0.2 s)
            self._server.server_close()
            with self._server.lock:
                conns = list(self._server.conns)
            for conn in conns:  # their threads read the end of stream and finish
                with contextlib.suppress(OSError):
                    conn.shutdown(socket.SHUT_RD)
        self._remove_socket_file()

    def __enter__(self) -> ControlSocketServer:
        return self if self._server is not None else self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _clear_stale(self) -> None:
        """Refuse a live or foreign path; unlink a socket file nobody listens on."""
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise PathNotSocketError(
                f"control socket path {self.path} exists and is not a socket;"
                " refusing to replace it (choose another control.socket_path)")
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as probe:
            probe.settimeout(1.0)
            try:
                probe.connect(self.path)
            except ConnectionRefusedError:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path)
                _log.info("removed stale control socket %s (its daemon is gone)", self.path)
                return
            except FileNotFoundError:
                return
            except OSError as exc:
                raise SocketInUseError(
                    f"control socket {self.path} exists and cannot be probed ({exc});"
                    " is another process listening there?") from exc
            if _answers_protocol(probe):
                raise SocketInUseError(
                    f"another maglev-rt daemon is already listening on {self.path};"
                    " stop it first (maglev-rt ctl stop) or choose another "
                    "control.socket_path")
        raise SocketInUseError(
            f"an unknown listener holds the control socket path {self.path} (it does not "
            "answer the maglev-rt protocol); stop that process or choose another "
            "control.socket_path")

    def _bind(self, server: _Server) -> None:
        old_umask = os.umask(0o177)
        try:
            server.server_bind()
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise SocketInUseError(f"control socket {self.path} was taken by another"
                                       " process while starting") from exc
            raise ControlSocketError(
                f"cannot bind the control socket {self.path}: {exc.strerror or exc}") from exc
        finally:
            os.umask(old_umask)
        st = os.lstat(self.path)
        self._inode = (st.st_dev, st.st_ino)  # ours from here on: removed if what follows fails
        os.chmod(self.path, 0o600)
        st = os.lstat(self.path)
        if not stat.S_ISSOCK(st.st_mode) or stat.S_IMODE(st.st_mode) != 0o600:
            raise ControlSocketError(f"control socket {self.path} has mode "
                                     f"{stat.S_IMODE(st.st_mode):04o} after chmod, not 0600")

    def _remove_socket_file(self) -> None:
        """Unlink the socket file if it is still the one this server bound."""
        if self._inode is None:
            return
        with _dir_lock(self._abspath):
            try:
                st = os.lstat(self._abspath)
            except FileNotFoundError:
                return
            if (st.st_dev, st.st_ino) == self._inode:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self._abspath)
            else:
                _log.warning("control socket %s was replaced by another process;"
                             " leaving it", self.path)
        self._inode = None


def _answers_protocol(sock: socket.socket, timeout_s: float = 1.0) -> bool:
    """Whether the listener on the connected ``sock`` answers a status request the way a
    maglev-rt daemon does (one JSON object with ``ok``, within ``timeout_s``)."""
    sock.settimeout(timeout_s)
    buf = b""
    try:
        sock.sendall(encode({"cmd": "status"}))
        while b"\n" not in buf and len(buf) < (1 << 20):
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk
        reply = json.loads(buf.split(b"\n", 1)[0])
    except (OSError, ValueError):
        return False
    return isinstance(reply, dict) and isinstance(reply.get("ok"), bool)


def ensure_private_dir(d: str | None = None) -> str:
    """Create the default socket's directory with mode 0700 (its parents as needed) and
    check it: a real directory (not a symlink), owned by us, closed to everyone else.

    Raises
    ------
    SocketOwnerError : it belongs to another user or others may enter it (someone may be
        squatting it: the daemon refuses to start rather than serve from there).
    ControlSocketError : it cannot be created.
    """
    d = d or default_socket_dir()
    try:
        os.makedirs(d, mode=0o700, exist_ok=True)
        st = os.lstat(d)
    except OSError as exc:
        raise ControlSocketError(f"cannot create the control socket directory {d}: "
                                 f"{exc.strerror or exc}") from exc
    me = os.geteuid()
    if not stat.S_ISDIR(st.st_mode):
        raise SocketOwnerError(f"control socket directory {d} is not a directory (a symlink?);"
                               " refusing it: remove it, or set control.socket_path")
    if st.st_uid != me or stat.S_IMODE(st.st_mode) & 0o077:
        raise SocketOwnerError(
            f"control socket directory {d} is owned by uid {st.st_uid} with mode "
            f"{stat.S_IMODE(st.st_mode):04o}; it must be yours (uid {me}) and 0700: another "
            "user may have created it to squat the socket; remove it, or set "
            "control.socket_path")
    return d


@contextlib.contextmanager
def _dir_lock(path: str) -> Iterator[None]:
    """An ``flock`` on the directory of ``path`` for the block, best effort: when the
    directory cannot be opened or stays locked for 2 s (anyone who may read it can lock it)
    the block runs unlocked; the lock only closes a start-up race between two daemons."""
    fd = -1
    with contextlib.suppress(OSError):
        fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY | os.O_DIRECTORY)
    try:
        for _ in range(1000 if fd >= 0 else 0):
            with contextlib.suppress(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            time.sleep(0.002)
        yield
    finally:
        if fd >= 0:
            os.close(fd)  # releases the lock
