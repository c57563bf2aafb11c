"""The control socket's transport: a UNIX-domain server for `maglev-rt ctl status|setpoint|stop`.

A stream socket (mode 0600, removed on close) carrying newline-delimited JSON; what a line
means is :mod:`maglev_rt.services.control_protocol` (the request protocol), who sends one is
:mod:`maglev_rt.services.control_client`. Anything malformed gets an error reply and
leaves the connection usable (except an over-long line, which closes it).

Threading and the real-time loop
--------------------------------
The server is one daemon thread running a :mod:`selectors` loop over non-blocking sockets;
it never runs on the control thread and the control thread never waits for it. The three
callbacks run on the server thread and must only read or set values (a snapshot for
``status_fn``, a validated assignment for ``setpoint_fn``, a flag for ``stop_fn``); they
must not take a lock the loop holds across a cycle. Under CPython the remaining way a
client could disturb the loop is CPU (the GIL), so the server's work is bounded per
client and per wake-up: reads are 4 KiB at a time, a connection with a request pending
or replies unsent is not read further (back-pressure instead of buffering), at most
``_BATCH_LINES`` requests are served per connection per round, and all requests share a
token bucket (``max_requests_per_s``). Other limits: ``max_line_bytes`` per request line
(longer: error reply, then close), ``max_connections`` at once (when full, the connection
idle the longest is closed with an error line to make room; if none is idle the new one
gets an error reply and is closed), and ``idle_timeout_s``: a connection must complete a
request (or receive reply bytes) at least that often, so a silent client or one trickling
a byte per second is closed with an error line.

Start-up and shutdown
---------------------
:meth:`ControlSocketServer.start` refuses a path where another daemon is listening
(:class:`SocketInUseError`) or where a non-socket file exists (:class:`PathNotSocketError`),
removes a stale socket file left by a dead process, binds under ``umask(0o177)`` (the umask
is process-wide, so it is held only around ``bind``; anything another thread creates in
that instant is made more private, never less), then ``chmod 0600`` and verifies. Probe,
unlink and bind are serialised against other starts and closes by an ``flock`` on the
socket's directory (held for milliseconds), so two daemons starting at once cannot both
believe they own the path. :meth:`~ControlSocketServer.close` removes the file only if it
is still the one this server bound.

The module is one piece (over 450 lines) because it is one state machine: the selector
loop, the per-connection buffers and the limits that bound its CPU share act on the same
connection table, and splitting them would spread one invariant over several files.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import selectors
import socket
import stat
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
from maglev_rt.services.control_protocol import RequestHandler, encode, error_reply

_log = logging.getLogger(__name__)

_RECV_BYTES = 4096  # one read per readiness event
_BATCH_LINES = 8  # requests served per connection per selector round
_ACCEPT_BATCH = 16  # connections accepted per selector round
_BACKLOG = 16
_MSG_NOSIGNAL = getattr(socket, "MSG_NOSIGNAL", 0)
_LISTENER, _WAKE = object(), object()


# --------------------------------------------------------------------------- errors


class SocketInUseError(ControlSocketError):
    """Another daemon is already listening on the socket path."""


class PathNotSocketError(ControlSocketError, FileExistsError):
    """The socket path exists and is not a socket (it is never removed)."""


# --------------------------------------------------------------------------- server


class _Bucket:
    """Token bucket: ``rate`` tokens per second, at most ``burst`` saved."""

    __slots__ = ("at_s", "burst", "rate", "tokens")

    def __init__(self, rate: float, burst: float, now_s: float) -> None:
        self.rate, self.burst, self.tokens, self.at_s = rate, burst, burst, now_s

    def take(self, now_s: float) -> bool:
        self.tokens = min(self.burst, self.tokens + (now_s - self.at_s) * self.rate)
        self.at_s = now_s
        if self.tokens < 1.0:
            return False
        self.tokens -= 1.0
        return True

    def wait_s(self, now_s: float) -> float:
        """Seconds until a token is available (0 if one is)."""
        have = min(self.burst, self.tokens + (now_s - self.at_s) * self.rate)
        return max(0.0, (1.0 - have) / self.rate)


class _Conn:
    """One client connection: its buffers and when it last made progress."""

    __slots__ = ("closing", "events", "inbuf", "last_s", "outbuf", "sock")

    def __init__(self, sock: socket.socket, now_s: float) -> None:
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.last_s = now_s
        self.closing = False  # flush outbuf, then close
        self.events = 0  # what it is registered for in the selector

    def has_line(self) -> bool:
        return b"\n" in self.inbuf


class ControlSocketServer:
    """UNIX-domain JSON-lines command server on its own thread.

    Parameters
    ----------
    path : str or Path
        Socket path (a relative path is relative to the working directory at start);
        ``""``: ``ctl.sock`` in the private directory :func:`ensure_private_dir` makes
        (:func:`~maglev_rt.services.control_client.default_socket_dir`).
    status_fn : callable
        ``status_fn() -> dict``: a JSON-able snapshot (numpy scalars and arrays, enums and
        non-finite floats are converted; NaN and inf become ``null``).
    setpoint_fn : callable
        ``setpoint_fn(r_v) -> None | str``: called with a finite float; returns None when
        the setpoint is accepted, else the message saying why it is refused.
    stop_fn : callable
        ``stop_fn() -> None``: asks the daemon to stop.
    audit_fn : callable, optional
        ``audit_fn(cmd, request, reply)`` after every request line (the audit trail; see
        :class:`~maglev_rt.services.control_protocol.RequestHandler`).
    max_connections : int
        Simultaneous connections; when full, the longest-idle one is closed to make room
        (if none is idle, the new one is sent an error line and closed).
    max_line_bytes : int
        Longest request line (without its newline); longer: error reply, then close.
    idle_timeout_s : float
        A connection that neither completes a request nor receives reply bytes for this
        long is sent an error line and closed.
    max_requests_per_s, request_burst : float, int
        Token bucket shared by all connections' requests (served round robin).
    max_accepts_per_s, accept_burst : float, int
        Token bucket of new connections; beyond it the listener is not polled and
        connections wait in the kernel's backlog. Both bound the server thread's CPU
        (and so its share of the GIL) whatever the clients do.

    Notes
    -----
    ``start()`` binds and starts the thread, ``close()`` stops it and removes the socket
    file; ``with ControlSocketServer(...) as srv:`` does both. Callback exceptions are
    caught, logged and answered as errors.
    """

    def __init__(
        self,
        path: str | Path,
        status_fn: Callable[[], dict[str, Any]],
        setpoint_fn: Callable[[float], str | None],
        stop_fn: Callable[[], None],
        *,
        audit_fn: Callable[[str, dict[str, Any] | None, dict[str, Any]], None] | None = None,
        max_connections: int = 16,
        max_line_bytes: int = 4096,
        idle_timeout_s: float = 5.0,
        max_requests_per_s: float = 200.0,
        request_burst: int = 50,
        max_accepts_per_s: float = 100.0,
        accept_burst: int = 50,
    ) -> None:
        for name, value in (("max_connections", max_connections),
                            ("max_line_bytes", max_line_bytes),
                            ("idle_timeout_s", idle_timeout_s),
                            ("max_requests_per_s", max_requests_per_s),
                            ("request_burst", request_burst),
                            ("max_accepts_per_s", max_accepts_per_s),
                            ("accept_burst", accept_burst)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self._private = not os.fspath(path)  # "" = the default, in a private directory
        self._path = resolve_socket_path(os.fspath(path))
        self._abspath = os.path.abspath(self._path)
        self._handler = RequestHandler(status_fn, setpoint_fn, stop_fn, audit_fn)
        self._max_conns = max_connections
        self._max_line = max_line_bytes
        self._idle_s = float(idle_timeout_s)
        now = time.monotonic()
        self._requests = _Bucket(float(max_requests_per_s), float(request_burst), now)
        self._accepts = _Bucket(float(max_accepts_per_s), float(accept_burst), now)
        self._accept_paused_until: float | None = None  # listener unregistered until then
        self._rr = 0
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._sel: selectors.BaseSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._conns: dict[int, _Conn] = {}
        self._inode: tuple[int, int] | None = None
        self._closed = False
        self._counters = dict.fromkeys(
            ("accepted", "rejected", "evicted", "idle_closed", "too_long", "requests",
             "error_replies"), 0)

    # ------------------------------------------------------------------ public

    @property
    def path(self) -> str:
        """The socket path, as given."""
        return self._path

    @property
    def serving(self) -> bool:
        """True while the server thread runs."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def connections(self) -> int:
        """Connections open right now."""
        return len(self._conns)

    def counters(self) -> dict[str, int]:
        """Connections accepted/rejected/idle-closed, requests, error replies, failures."""
        return {**self._counters, "callback_failures": self._handler.callback_failures}

    def start(self) -> ControlSocketServer:
        """Bind the socket (mode 0600) and start serving on a daemon thread.

        Returns
        -------
        ControlSocketServer
            ``self``.

        Raises
        ------
        SocketInUseError
            Another daemon listens on the path (or the path cannot be probed).
        PathNotSocketError
            The path exists and is not a socket.
        ControlSocketError
            The socket cannot be bound or given mode 0600.
        RuntimeError
            Already started, or closed.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError(f"control socket server on {self._path} is closed")
            if self._thread is not None:
                raise RuntimeError(f"control socket server on {self._path} already started")
            self._abspath = os.path.abspath(self._path)  # for removal, whatever cwd does later
            if self._private:
                ensure_private_dir(os.path.dirname(self._abspath))
            with _dir_lock(self._abspath):
                self._clear_stale()
                listener = self._bind()
            try:
                self._wake_r, self._wake_w = socket.socketpair()
                for s in (self._wake_r, self._wake_w):
                    s.setblocking(False)
                self._sel = selectors.DefaultSelector()
                self._sel.register(listener, selectors.EVENT_READ, _LISTENER)
                self._sel.register(self._wake_r, selectors.EVENT_READ, _WAKE)
                self._listener = listener
                self._thread = threading.Thread(
                    target=self._serve, name="maglev-rt-ctl", daemon=True)
                self._thread.start()
            except BaseException:
                self._teardown_sockets()
                listener.close()
                self._remove_socket_file()
                self._thread = None
                raise
        return self

    def close(self) -> None:
        """Stop the thread, close every connection, remove the socket file (idempotent).

        Safe to call from a callback (it then does not wait for the thread, which ends
        as soon as the callback returns).
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            thread = self._thread
        self._stopping.set()
        self._wake()
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._remove_socket_file()

    def __enter__(self) -> ControlSocketServer:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------ binding

    def _clear_stale(self) -> None:
        """Refuse a live or foreign path; unlink a socket file nobody listens on."""
        try:
            st = os.lstat(self._path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise PathNotSocketError(
                f"control socket path {self._path} exists and is not a socket;"
                " refusing to replace it (choose another control.socket_path)")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(self._path)
        except ConnectionRefusedError:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._path)
            _log.info("removed stale control socket %s (its daemon is gone)", self._path)
            return
        except FileNotFoundError:
            return
        except OSError as exc:
            raise SocketInUseError(
                f"control socket {self._path} exists and cannot be probed ({exc});"
                " is another maglev-rt daemon running there?") from exc
        finally:
            probe.close()
        raise SocketInUseError(
            f"another maglev-rt daemon is already listening on {self._path};"
            " stop it first (maglev-rt ctl stop) or choose another control.socket_path")

    def _bind(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old_umask = os.umask(0o177)
        try:
            sock.bind(self._path)
        except OSError as exc:
            sock.close()
            if exc.errno == errno.EADDRINUSE:
                raise SocketInUseError(
                    f"control socket {self._path} was taken by another process while"
                    " starting") from exc
            raise ControlSocketError(
                f"cannot bind the control socket {self._path}: {exc.strerror or exc}") from exc
        finally:
            os.umask(old_umask)
        try:
            os.chmod(self._path, 0o600)
            st = os.lstat(self._path)
            mode = stat.S_IMODE(st.st_mode)
            if not stat.S_ISSOCK(st.st_mode) or mode != 0o600:
                raise ControlSocketError(
                    f"control socket {self._path} has mode {mode:04o} after chmod, not 0600")
            self._inode = (st.st_dev, st.st_ino)
            sock.listen(_BACKLOG)
            sock.setblocking(False)
        except BaseException:
            sock.close()
            self._remove_socket_file(force=True)
            raise
        return sock

    def _remove_socket_file(self, force: bool = False) -> None:
        """Unlink the socket file if it is still ours (or, with force, whatever it is)."""
        if self._inode is None and not force:
            return
        with _dir_lock(self._abspath):
            try:
                st = os.lstat(self._abspath)
            except FileNotFoundError:
                return
            if force or (st.st_dev, st.st_ino) == self._inode:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self._abspath)
            else:
                _log.warning("control socket %s was replaced by another process;"
                             " leaving it", self._path)
        self._inode = None

    # ------------------------------------------------------------------ the loop

    def _wake(self) -> None:
        w = self._wake_w
        if w is not None:
            with contextlib.suppress(OSError):
                w.send(b"x")

    def _serve(self) -> None:
        assert self._sel is not None
        try:
            while not self._stopping.is_set():
                events = self._sel.select(self._select_timeout(time.monotonic()))
                now = time.monotonic()
                for key, mask in events:
                    if key.data is _WAKE:
                        with contextlib.suppress(OSError):
                            while self._wake_r is not None and self._wake_r.recv(4096):
                                pass
                    elif key.data is _LISTENER:
                        self._accept(now)
                    else:
                        self._guarded(key.data, self._on_event, key.data, mask, now)
                if self._stopping.is_set():
                    break
                self._serve_backlog(now)
                self._sweep_idle(now)
                self._resume_accepting(now)
        except Exception:
            _log.exception("control socket server on %s stopped on an error", self._path)
        finally:
            for conn in list(self._conns.values()):
                self._drop(conn)
            self._teardown_sockets()

    def _teardown_sockets(self) -> None:
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        self._listener = self._wake_r = self._wake_w = None
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    def _guarded(self, conn: _Conn, fn: Callable[..., None], *args: Any) -> None:
        """Run fn on one connection; a bug there drops that connection, not the server."""
        try:
            fn(*args)
        except Exception:
            _log.exception("control socket: dropping a connection after an error")
            self._drop(conn)

    def _select_timeout(self, now_s: float) -> float:
        timeout = 1.0
        if any(c.has_line() and not c.outbuf for c in self._conns.values()):
            timeout = self._requests.wait_s(now_s)
        if self._conns:
            first = min(c.last_s for c in self._conns.values())
            timeout = min(timeout, first + self._idle_s - now_s)
        if self._accept_paused_until is not None:
            timeout = min(timeout, self._accept_paused_until - now_s)
        return max(0.0, timeout)

    def _pause_accepting(self, now_s: float, for_s: float) -> None:
        assert self._sel is not None and self._listener is not None
        if self._accept_paused_until is None:
            self._sel.unregister(self._listener)
        self._accept_paused_until = now_s + for_s

    def _resume_accepting(self, now_s: float) -> None:
        if self._accept_paused_until is not None and now_s >= self._accept_paused_until:
            assert self._sel is not None and self._listener is not None
            self._sel.register(self._listener, selectors.EVENT_READ, _LISTENER)
            self._accept_paused_until = None

    def _accept(self, now_s: float) -> None:
        assert self._listener is not None and self._sel is not None
        for _ in range(_ACCEPT_BATCH):
            if not self._accepts.take(now_s):
                self._pause_accepting(now_s, max(self._accepts.wait_s(now_s), 0.001))
                return
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                self._accepts.tokens += 1.0  # nothing was accepted
                return
            except OSError as exc:  # EMFILE and the like: try again a little later
                _log.warning("control socket: accept failed: %s", exc)
                self._pause_accepting(now_s, 0.1)
                return
            sock.setblocking(False)
            if len(self._conns) >= self._max_conns:
                self._evict_idle()
            if len(self._conns) >= self._max_conns:
                self._counters["rejected"] += 1
                with contextlib.suppress(OSError):
                    sock.send(encode(error_reply(
                        f"too many connections (at most {self._max_conns}); try again")),
                        _MSG_NOSIGNAL)
                sock.close()
                continue
            conn = _Conn(sock, now_s)
            self._conns[sock.fileno()] = conn
            self._counters["accepted"] += 1
            self._update_interest(conn)

    def _evict_idle(self) -> None:
        """The table is full: close the connection idle the longest (nothing pending, no
        reply unsent), so idle clients cannot lock out a new one."""
        idle = [c for c in self._conns.values()
                if not c.has_line() and not c.outbuf and not c.closing]
        if not idle:
            return
        conn = min(idle, key=lambda c: c.last_s)
        self._counters["evicted"] += 1
        with contextlib.suppress(OSError):
            conn.sock.send(encode(error_reply(
                f"connection limit ({self._max_conns}) reached: closing this connection, "
                "idle the longest")), _MSG_NOSIGNAL)
        self._drop(conn)

    def _on_event(self, conn: _Conn, mask: int, now_s: float) -> None:
        if mask & selectors.EVENT_WRITE:
            self._flush(conn, now_s)
        if mask & selectors.EVENT_READ and conn.sock.fileno() in self._conns:
            self._read(conn)
        if conn.sock.fileno() in self._conns:
            self._update_interest(conn)

    def _read(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:  # end of stream: a last request without its newline still counts
            if conn.inbuf.strip():
                conn.inbuf += b"\n"
            else:
                conn.inbuf.clear()
            conn.closing = True
            if not conn.has_line() and not conn.outbuf:
                self._drop(conn)
            return
        conn.inbuf += data
        if not conn.has_line() and len(conn.inbuf) > self._max_line:
            self._too_long(conn)

    def _too_long(self, conn: _Conn) -> None:
        self._counters["too_long"] += 1
        self._counters["error_replies"] += 1
        conn.inbuf.clear()
        conn.outbuf += encode(error_reply(
            f"request line longer than {self._max_line} bytes; closing the connection"))
        conn.closing = True

    def _serve_backlog(self, now_s: float) -> None:
        conns = list(self._conns.values())
        if conns:  # round robin: when tokens are scarce, no connection is always first
            self._rr = (self._rr + 1) % len(conns)
            conns = conns[self._rr:] + conns[:self._rr]
        for conn in conns:
            if conn.outbuf or not conn.has_line():
                if conn.closing and not conn.outbuf and not conn.has_line():
                    self._drop(conn)
                continue
            self._guarded(conn, self._serve_lines, conn, now_s)

    def _serve_lines(self, conn: _Conn, now_s: float) -> None:
        for _ in range(_BATCH_LINES):
            end = conn.inbuf.find(b"\n")
            if end < 0:
                break
            if end > self._max_line:
                self._too_long(conn)
                break
            if not self._requests.take(now_s):
                break
            line = bytes(conn.inbuf[:end])
            del conn.inbuf[:end + 1]
            reply = self._handler.handle(line)
            self._counters["requests"] += 1
            if not reply.get("ok"):
                self._counters["error_replies"] += 1
            conn.outbuf += encode(reply)
            conn.last_s = now_s
        if conn.outbuf:
            self._flush(conn, now_s)
        if conn.sock.fileno() in self._conns:
            self._update_interest(conn)

    def _flush(self, conn: _Conn, now_s: float) -> None:
        if conn.outbuf:
            try:
                sent = conn.sock.send(conn.outbuf, _MSG_NOSIGNAL)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(conn)
                return
            if sent:
                del conn.outbuf[:sent]
                conn.last_s = now_s
        if conn.closing and not conn.outbuf and not conn.has_line():
            self._drop(conn)

    def _sweep_idle(self, now_s: float) -> None:
        for conn in list(self._conns.values()):
            if conn.has_line() and not conn.outbuf:
                conn.last_s = now_s  # waiting for us (rate limit), not idle
            elif now_s - conn.last_s > self._idle_s:
                self._counters["idle_closed"] += 1
                if not conn.outbuf:  # never splice into a half-sent reply
                    with contextlib.suppress(OSError):
                        conn.sock.send(encode(error_reply(
                            f"connection idle for more than {self._idle_s:g} s; closing")),
                            _MSG_NOSIGNAL)
                self._drop(conn)

    def _update_interest(self, conn: _Conn) -> None:
        """Read only when nothing is pending (back-pressure); write while replies wait."""
        assert self._sel is not None
        want = 0
        if not conn.closing and not conn.outbuf and not conn.has_line():
            want |= selectors.EVENT_READ
        if conn.outbuf:
            want |= selectors.EVENT_WRITE
        if want == conn.events:
            return
        if conn.events == 0:
            self._sel.register(conn.sock, want, conn)
        elif want == 0:
            self._sel.unregister(conn.sock)
        else:
            self._sel.modify(conn.sock, want, conn)
        conn.events = want

    def _drop(self, conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd < 0 or self._conns.pop(fd, None) is None:
            return
        if conn.events and self._sel is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(conn.sock)
            conn.events = 0
        conn.sock.close()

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
def _dir_lock(path: str, wait_s: float = 2.0) -> Iterator[None]:
    """Hold an ``flock`` on the directory of ``path`` (best effort, bounded wait).

    Serialises probe/unlink/bind and unlink-on-close between servers on one directory.
    If the directory cannot be opened or stays locked for ``wait_s``, proceed unlocked:
    the lock only narrows a start-up race, it is not needed for correctness otherwise.
    """
    try:
        fd = os.open(os.path.dirname(path) or ".", os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        fd = -1
    locked = False
    try:
        deadline = time.monotonic() + wait_s
        while fd >= 0:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                locked = True
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    _log.warning("could not lock %s; starting without it", path)
                    break
                time.sleep(0.002)
            except OSError:
                break
        yield
    finally:
        if locked:
            fcntl.flock(fd, fcntl.LOCK_UN)
        if fd >= 0:
            os.close(fd)
