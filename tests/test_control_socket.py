"""Tests of the control socket: protocol, file handling, bounds, client and CLI.

Timing: nothing here asserts a tight wall-clock bound. Robustness tests check that another
client's request *is answered* (within a generous client timeout) while a stuck client
is connected, and the idle timeout is set short so that closing is observed quickly.
"""

from __future__ import annotations

import contextlib
import enum
import json
import math
import os
import shutil
import socket
import stat
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from maglev_rt.services.control_client import (
    EXIT_NO_DAEMON,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_USAGE,
    ControlSocketError,
    DaemonNotListeningError,
    DaemonSocketMissingError,
    NoDaemonError,
    SocketOwnerError,
    ctl_main,
    format_status,
    request,
)
from maglev_rt.services.control_server import (
    ControlSocketServer,
    PathNotSocketError,
    SocketInUseError,
)

TIMEOUT_S = 10.0  # generous: a client's deadline, never a performance claim


class State(enum.Enum):
    RUNNING = "running"


class Fake:
    """Callbacks recording what reached them; setpoints outside [0, 1] V are refused."""

    def __init__(self) -> None:
        self.setpoints: list[float] = []
        self.stops = 0
        self.status: dict[str, Any] = {
            "state": State.RUNNING, "y_v": 0.25, "r_v": 0.5, "u_v": 1.75,
            "lateness_us": {"p50": 12.0, "p99": 80.5}, "misses": 0, "nan": math.nan,
        }

    def status_fn(self) -> dict[str, Any]:
        return self.status

    def setpoint_fn(self, r_v: float) -> str | None:
        if not 0.0 <= r_v <= 1.0:
            return f"r_v = {r_v} V outside the output limits [0, 1] V"
        self.setpoints.append(r_v)
        return None

    def stop_fn(self) -> None:
        self.stops += 1


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    # Short path: a UNIX socket address is limited to ~107 bytes; pytest's tmp_path is long.
    d = Path(tempfile.mkdtemp(prefix="mrt-", dir="/tmp"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def fake() -> Fake:
    return Fake()


def _server(path: Path, fake: Fake, **kw: Any) -> ControlSocketServer:
    return ControlSocketServer(path, fake.status_fn, fake.setpoint_fn, fake.stop_fn, **kw)


@pytest.fixture
def server(sock_dir: Path, fake: Fake) -> Iterator[ControlSocketServer]:
    with _server(sock_dir / "ctl.sock", fake, idle_timeout_s=1.0) as srv:
        yield srv


def _connect(path: str | Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(TIMEOUT_S)
    s.connect(os.fspath(path))
    return s


def _readline(s: socket.socket) -> bytes:
    buf = b""
    while not buf.endswith(b"\n"):
        chunk = s.recv(65536)
        if not chunk:
            break
        buf += chunk
    return buf


def _ask(s: socket.socket, raw: bytes) -> dict[str, Any]:
    s.sendall(raw)
    line = _readline(s)
    assert line.endswith(b"\n"), line
    reply = json.loads(line)
    assert isinstance(reply, dict)
    return reply


def _status_ok(path: str | Path) -> bool:
    return request(path, {"cmd": "status"}, timeout_s=TIMEOUT_S)["ok"] is True


# --------------------------------------------------------------------------- protocol


def test_status_round_trip(server: ControlSocketServer) -> None:
    reply = request(server.path, {"cmd": "status"})
    assert reply == {"ok": True, "status": {
        "state": "running", "y_v": 0.25, "r_v": 0.5, "u_v": 1.75,
        "lateness_us": {"p50": 12.0, "p99": 80.5}, "misses": 0, "nan": None}}


def test_setpoint_accepted_and_refused(server: ControlSocketServer, fake: Fake) -> None:
    assert request(server.path, {"cmd": "setpoint", "r_v": 0.5}) == {"ok": True}
    assert request(server.path, {"cmd": "setpoint", "r_v": 1}) == {"ok": True}
    assert fake.setpoints == [0.5, 1.0]
    assert all(type(v) is float for v in fake.setpoints)
    reply = request(server.path, {"cmd": "setpoint", "r_v": 7.5})
    assert reply == {"ok": False, "error": "r_v = 7.5 V outside the output limits [0, 1] V"}
    assert fake.setpoints == [0.5, 1.0]


def test_stop_calls_stop_fn(server: ControlSocketServer, fake: Fake) -> None:
    assert request(server.path, {"cmd": "stop"}) == {"ok": True}
    assert fake.stops == 1


MALFORMED = [
    (b"not json\n", "request is not valid JSON"),
    (b"[1, 2]\n", "request must be a JSON object, got an array"),
    (b'"status"\n', "request must be a JSON object, got a string"),
    (b"\n", "empty request"),
    (b"\xff\xfe\n", "not valid UTF-8"),
    (b"[" * 3000 + b"\n", "request is not valid JSON"),
    (b"{}\n", 'missing key "cmd"'),
    (b'{"cmd": 3}\n', '"cmd" must be a string, got a number'),
    (b'{"cmd": "stauts"}\n', 'unknown cmd "stauts"; expected one of "status", "setpoint",'
                             ' "stop" (did you mean "status"?)'),
    (b'{"cmd": "setpoint"}\n', 'setpoint needs "r_v"'),
    (b'{"cmd": "setpoint", "rv": 0.5}\n', 'unknown key "rv" for cmd "setpoint"'),
    (b'{"cmd": "setpoint", "r_v": 0.5, "x": 1}\n', 'unknown key "x"'),
    (b'{"cmd": "setpoint", "r_v": "0.5"}\n', '"r_v" must be a number (V), got a string'),
    (b'{"cmd": "setpoint", "r_v": true}\n', '"r_v" must be a number (V), got a boolean'),
    (b'{"cmd": "setpoint", "r_v": null}\n', '"r_v" must be a number (V), got null'),
    (b'{"cmd": "setpoint", "r_v": [0.5]}\n', '"r_v" must be a number (V), got an array'),
    (b'{"cmd": "setpoint", "r_v": NaN}\n', '"r_v" must be a finite number (V), got nan'),
    (b'{"cmd": "setpoint", "r_v": Infinity}\n', '"r_v" must be a finite number (V), got inf'),
    (b'{"cmd": "setpoint", "r_v": -1e999}\n', '"r_v" must be a finite number (V), got -inf'),
    (b'{"cmd": "setpoint", "r_v": 1' + b"0" * 400 + b"}\n", '"r_v" is out of the range'),
    (b'{"cmd": "stop", "now": true}\n', 'unknown key "now" for cmd "stop"'),
]


@pytest.mark.parametrize(("raw", "message"), MALFORMED)
def test_malformed_requests_get_their_message_and_reach_nothing(
        server: ControlSocketServer, fake: Fake, raw: bytes, message: str) -> None:
    with _connect(server.path) as s:
        reply = _ask(s, raw)
        assert reply["ok"] is False
        assert message in reply["error"]
        # The connection stays usable.
        assert _ask(s, b'{"cmd": "status"}\n')["ok"] is True
    assert fake.setpoints == []
    assert fake.stops == 0


def test_pipelined_requests_answered_in_order(server: ControlSocketServer, fake: Fake) -> None:
    lines = b"".join(json.dumps({"cmd": "setpoint", "r_v": i / 100}).encode() + b"\n"
                     for i in range(30))
    with _connect(server.path) as s:
        s.sendall(lines + b'{"cmd": "stop"}\r\n')
        got = b""
        while got.count(b"\n") < 31:
            got += s.recv(65536)
    replies = [json.loads(x) for x in got.splitlines()]
    assert replies == [{"ok": True}] * 31
    assert fake.setpoints == [i / 100 for i in range(30)]
    assert fake.stops == 1


def test_last_request_without_newline_is_served_at_end_of_stream(
        server: ControlSocketServer) -> None:
    with _connect(server.path) as s:
        s.sendall(b'{"cmd": "status"}')
        s.shutdown(socket.SHUT_WR)
        assert json.loads(_readline(s))["ok"] is True
        assert s.recv(10) == b""


def test_callback_exceptions_are_reported(sock_dir: Path) -> None:
    def boom() -> dict[str, Any]:
        raise RuntimeError("snapshot unavailable")

    def bad_setpoint(r_v: float) -> str | None:
        raise ValueError("nope")

    def stop() -> None:
        raise OSError("eh")

    with ControlSocketServer(sock_dir / "c.sock", boom, bad_setpoint, stop) as srv, \
            _connect(srv.path) as s:
        assert _ask(s, b'{"cmd": "status"}\n') == {
            "ok": False, "error": "status_fn failed: RuntimeError: snapshot unavailable"}
        assert _ask(s, b'{"cmd": "setpoint", "r_v": 1}\n') == {
            "ok": False, "error": "setpoint_fn failed: ValueError: nope"}
        assert _ask(s, b'{"cmd": "stop"}\n')["error"] == "stop_fn failed: OSError: eh"
        assert srv.handler.callback_failures == 3


def test_unserialisable_status_is_an_error_not_a_crash(sock_dir: Path, fake: Fake) -> None:
    fake.status = {"thing": object()}
    with _server(sock_dir / "c.sock", fake) as srv:
        reply = request(srv.path, {"cmd": "status"})
        assert reply["ok"] is False
        assert "not JSON-serializable" in reply["error"]
        fake.status = {"ok": 1}
        assert request(srv.path, {"cmd": "status"}) == {"ok": True, "status": {"ok": 1}}


# --------------------------------------------------------------------------- the file


def test_socket_mode_is_0600_whatever_the_umask(sock_dir: Path, fake: Fake) -> None:
    old = os.umask(0)
    try:
        srv = _server(sock_dir / "c.sock", fake).start()
    finally:
        os.umask(old)
    try:
        st = os.lstat(srv.path)
        assert stat.S_ISSOCK(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == 0o600
        assert os.umask(old) == old  # the umask was restored
    finally:
        srv.close()


def test_file_removed_on_close_and_close_is_idempotent(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "c.sock"
    srv = _server(path, fake).start()
    assert srv.serving and path.exists()
    srv.close()
    assert not srv.serving
    assert not path.exists()
    srv.close()
    with pytest.raises(RuntimeError, match="closed"):
        srv.start()
    with pytest.raises(DaemonSocketMissingError):
        request(path, {"cmd": "status"})


def test_context_manager_removes_file(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "c.sock"
    with _server(path, fake) as srv:
        assert _status_ok(srv.path)
    assert not path.exists()


def test_stale_socket_file_is_replaced(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "c.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(os.fspath(path))  # as a crashed daemon leaves it: bound, never unlinked
    dead.close()
    assert stat.S_ISSOCK(os.lstat(path).st_mode)
    with pytest.raises(DaemonNotListeningError, match="no maglev-rt daemon listening on"):
        request(path, {"cmd": "status"})
    with _server(path, fake) as srv:
        assert _status_ok(srv.path)


def test_second_server_on_a_live_path_refuses(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "c.sock"
    with _server(path, fake) as first:
        second = _server(path, Fake())
        with pytest.raises(SocketInUseError, match=f"already listening on {path}"):
            second.start()
        assert isinstance(SocketInUseError("x"), OSError)
        assert _status_ok(first.path)  # the first one is untouched
        second.close()  # closing the refused one must not remove the first one's file
        assert _status_ok(first.path)


def test_a_non_socket_file_is_never_replaced(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "c.sock"
    path.write_text("precious")
    with pytest.raises(PathNotSocketError, match="exists and is not a socket"):
        _server(path, fake).start()
    assert path.read_text() == "precious"


def test_bind_failure_names_the_path(sock_dir: Path, fake: Fake) -> None:
    path = sock_dir / "no-such-dir" / "c.sock"
    with pytest.raises(ControlSocketError, match=f"cannot bind the control socket {path}"):
        _server(path, fake).start()


def test_close_from_a_callback_does_not_deadlock(sock_dir: Path) -> None:
    holder: list[ControlSocketServer] = []

    def stop() -> None:
        holder[0].close()

    srv = ControlSocketServer(sock_dir / "c.sock", dict, lambda r: None, stop)
    holder.append(srv)
    srv.start()
    assert request(srv.path, {"cmd": "stop"}) == {"ok": True}
    _wait_for(lambda: not srv.serving)
    assert not Path(srv.path).exists()


# --------------------------------------------------------------------------- robustness


def test_silent_client_does_not_delay_others_and_is_closed(
        server: ControlSocketServer) -> None:
    with _connect(server.path) as idle:
        assert _status_ok(server.path)
        # idle_timeout_s = 1: the server says why and closes.
        reply = json.loads(_readline(idle))
        assert reply["ok"] is False and "idle" in reply["error"]
        assert idle.recv(10) == b""


def test_megabyte_line_is_refused_and_does_not_delay_others(
        server: ControlSocketServer) -> None:
    s = _connect(server.path)
    t = threading.Thread(target=lambda: _send_quietly(s, b"x" * 1_000_000), daemon=True)
    t.start()
    try:
        assert _status_ok(server.path)
        reply = json.loads(_readline(s))
        assert reply == {"ok": False, "error": "request line longer than 4096 bytes;"
                                               " closing the connection"}
        assert _status_ok(server.path)
    finally:
        t.join(TIMEOUT_S)
        s.close()
    # Through the client function too: the reply is read even though the send fails.
    reply = request(server.path, {"cmd": "setpoint", "r_v": 0.5, "pad": "y" * 100_000})
    assert reply["ok"] is False and "longer than 4096 bytes" in reply["error"]


def _wait_for(cond: Callable[[], bool]) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def _send_quietly(s: socket.socket, data: bytes) -> None:
    with contextlib.suppress(OSError):
        s.sendall(data)


def test_client_that_never_reads_does_not_block_others(server: ControlSocketServer) -> None:
    s = _connect(server.path)
    t = threading.Thread(target=lambda: _send_quietly(s, b'{"cmd": "status"}\n' * 200_000),
                         daemon=True)
    t.start()
    try:
        for _ in range(3):
            assert _status_ok(server.path)
    finally:
        s.shutdown(socket.SHUT_RDWR)  # wakes the blocked sendall
        t.join(TIMEOUT_S)
        s.close()


def test_many_connections_at_once(sock_dir: Path, fake: Fake) -> None:
    with _server(sock_dir / "c.sock", fake, max_connections=8, idle_timeout_s=2.0) as srv:
        results: list[bool] = []
        lock = threading.Lock()

        def client() -> None:
            ok = _status_ok(srv.path)
            with lock:
                results.append(ok)

        for _ in range(5):  # 5 waves of 8 concurrent clients
            _wait_for(lambda: srv.connections == 0)  # the last wave's ends are seen
            threads = [threading.Thread(target=client) for _ in range(8)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(TIMEOUT_S)
        assert results == [True] * 40

        _wait_for(lambda: srv.connections == 0)
        assert _status_ok(srv.path)


def test_ctl_refuses_a_socket_owned_by_another_user(sock_dir: Path, fake: Fake) -> None:
    """An impostor: a listening socket another user owns (chown as root) is refused before
    anything is sent."""
    if os.geteuid() != 0:
        pytest.skip("needs root to give the socket another owner")
    with _server(sock_dir / "c.sock", fake) as srv:
        os.chown(srv.path, 65534, 65534)
        with pytest.raises(SocketOwnerError, match="owned by uid 65534"):
            request(srv.path, {"cmd": "stop"})
        assert ctl_main(["stop"], srv.path) == EXIT_NO_DAEMON
        assert fake.stops == 0  # nothing reached it
        os.chown(srv.path, 0, 0)
        assert request(srv.path, {"cmd": "status"})["ok"] is True


def test_default_socket_lives_in_a_private_directory(tmp_path: Path, fake: Fake,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    run_dir = Path(tempfile.mkdtemp(prefix="xdg-", dir="/tmp"))
    try:
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(run_dir))
        with ControlSocketServer("", fake.status_fn, fake.setpoint_fn, fake.stop_fn) as srv:
            assert srv.path == str(run_dir / "maglev-rt" / "ctl.sock")
            assert stat.S_IMODE(os.stat(run_dir / "maglev-rt").st_mode) == 0o700
            assert ctl_main(["status"], "") == EXIT_OK
        assert not (run_dir / "maglev-rt" / "ctl.sock").exists()
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def test_squatted_socket_directory_is_refused(fake: Fake, monkeypatch: pytest.MonkeyPatch) -> None:
    """Another user created the private directory first (world-writable, their uid): the
    daemon refuses to serve from it."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create a directory owned by another user")
    run_dir = Path(tempfile.mkdtemp(prefix="xdg-", dir="/tmp"))
    try:
        monkeypatch.setenv("XDG_RUNTIME_DIR", str(run_dir))
        squat = run_dir / "maglev-rt"
        squat.mkdir(mode=0o777)
        os.chmod(squat, 0o777)
        os.chown(squat, 65534, 65534)
        srv = ControlSocketServer("", fake.status_fn, fake.setpoint_fn, fake.stop_fn)
        with pytest.raises(SocketOwnerError, match="owned by uid 65534 with mode 0777"):
            srv.start()
        assert list(squat.iterdir()) == []
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def test_connections_beyond_max_connections_get_a_line_and_are_closed(
        sock_dir: Path, fake: Fake) -> None:
    """The bound on threads: one connection more than max_connections is told why and
    closed; once one closes, a new client is served."""
    with _server(sock_dir / "c.sock", fake, max_connections=2, idle_timeout_s=60.0) as srv:
        held = [_connect(srv.path), _connect(srv.path)]
        try:
            _wait_for(lambda: srv.connections == 2)
            reply = request(srv.path, {"cmd": "status"}, timeout_s=TIMEOUT_S)
            assert reply == {"ok": False, "error": "too many connections (at most 2);"
                                                   " try again"}
            assert ctl_main(["stop"], srv.path) == EXIT_REFUSED and fake.stops == 0
            held.pop().close()
            _wait_for(lambda: srv.connections == 1)
            assert _status_ok(srv.path)
        finally:
            for h in held:
                h.close()


def test_idle_connections_holding_every_slot_are_closed_after_the_timeout(
        sock_dir: Path, fake: Fake) -> None:
    """Stuck clients that fill the table delay a new one by at most idle_timeout_s."""
    with _server(sock_dir / "c.sock", fake, max_connections=2, idle_timeout_s=0.5) as srv:
        held = [_connect(srv.path), _connect(srv.path)]
        try:
            for h in held:
                assert b"idle for more than 0.5 s" in _readline(h)
            _wait_for(lambda: srv.connections == 0)
            assert _status_ok(srv.path)
        finally:
            for h in held:
                h.close()


def test_close_ends_open_connections(sock_dir: Path, fake: Fake) -> None:
    srv = _server(sock_dir / "c.sock", fake, idle_timeout_s=60.0).start()
    with _connect(srv.path) as held:
        assert _ask(held, b'{"cmd": "status"}\n')["ok"] is True
        srv.close()
        assert held.recv(10) == b""  # at once, not after the 60 s idle timeout
    _wait_for(lambda: srv.connections == 0)


def test_every_request_is_audited_with_its_sender(sock_dir: Path, fake: Fake) -> None:
    """audit_fn gets (cmd, request, reply, peer) for valid and malformed requests; peer is
    the client's SO_PEERCRED (here this very process) with its /proc/PID/comm name; Audit
    writes all three into the event."""
    from maglev_rt.services.audit import Audit

    seen: list[tuple[Any, ...]] = []
    with _server(sock_dir / "c.sock", fake,
                 audit_fn=lambda *a: seen.append(a)) as srv, _connect(srv.path) as s:
        _ask(s, b'{"cmd": "setpoint", "r_v": 0.5}\n')
        _ask(s, b'{"cmd": "stpo"}\n')
    comm = Path(f"/proc/{os.getpid()}/comm").read_text().strip()
    me = (os.getpid(), os.geteuid(), os.getegid(), comm)
    assert comm and seen[0] == ("setpoint", {"cmd": "setpoint", "r_v": 0.5}, {"ok": True}, me)
    assert seen[1][0] == "" and seen[1][1] is None and seen[1][3] == me
    audit = Audit()
    audit.ctl(*seen[0])
    audit.ctl(*seen[1])
    who = f"pid {me[0]}, uid {me[1]}, {comm}"
    assert [text for _, text in audit._pending] == [
        f"ctl setpoint r_v=0.5: accepted [{who}]",
        f"ctl request: refused: {seen[1][2]['error']} [{who}]"]
    assert audit.status()["last_setpoint"] == f"setpoint r_v=0.5: accepted by {who}"


def test_status_polls_are_counted_not_logged_and_changes_are() -> None:
    """A monitoring script's status (and get) polls: counted, no event; a refused poll, a
    setpoint and a set are events; ``status`` shows the count and the last changes."""
    from maglev_rt.services.audit import Audit

    audit = Audit()
    peer = (42, 1000, 1000, "monitor")
    for _ in range(50):
        audit.ctl("status", {"cmd": "status"}, {"ok": True, "status": {}}, peer)
    audit.ctl("get", {"cmd": "get", "key": "controller.rho"}, {"ok": True, "value": 1.0}, peer)
    audit.ctl("status", {"cmd": "status", "x": 1}, {"ok": False, "error": "unknown key"}, peer)
    audit.ctl("set", {"cmd": "set", "key": "controller.rho", "value": 20},
              {"ok": True, "key": "controller.rho", "value": 20.0, "was": 1.0, "cycle": 7},
              (43, 0, 0, "maglev-rt"))
    assert audit.polls == 51
    assert [k for k, _ in audit._pending] == ["refused", "config"]
    assert audit._pending[1][1] == ("ctl set controller.rho = 20.0 (was 1.0), in force from "
                                    "cycle 7 [pid 43, uid 0, maglev-rt]")
    st = audit.status()
    assert st["status_polls"] == 51 and st["last_setpoint"] == "-"
    assert st["last_set"] == ("set controller.rho = 20.0 (was 1.0), in force from cycle 7 "
                              "by pid 43, uid 0, maglev-rt")


@pytest.mark.parametrize("answer", [b"", b"HTTP/1.1 400 Bad Request\r\n\r\n", None])
def test_a_listener_that_does_not_speak_the_protocol_is_an_unknown_listener(
        sock_dir: Path, fake: Fake, answer: bytes | None) -> None:
    """Something squatting the path that closes at once, answers garbage or stays silent
    is "an unknown listener", not "another maglev-rt daemon"; the path is left alone."""
    path = sock_dir / "c.sock"
    squat = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    squat.bind(os.fspath(path))
    squat.listen(4)
    done = threading.Event()

    def serve() -> None:
        with contextlib.suppress(OSError):
            conn, _ = squat.accept()
            with conn:
                if answer is not None:
                    conn.sendall(answer)
                    return
                done.wait(TIMEOUT_S)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        with pytest.raises(SocketInUseError, match="an unknown listener holds the control "
                           f"socket path {path} .it does not answer the maglev-rt protocol"):
            _server(path, fake).start()
        assert stat.S_ISSOCK(os.lstat(path).st_mode)
    finally:
        done.set()
        squat.close()
        t.join(TIMEOUT_S)


def test_set_and_get_requests_reach_their_callbacks_validated(sock_dir: Path,
                                                              fake: Fake) -> None:
    got: list[tuple[Any, ...]] = []

    def set_fn(key: str, value: Any) -> dict[str, Any] | str:
        got.append((key, value))
        return "no such key" if key == "nope" else {"key": key, "value": value, "was": 1.0,
                                                     "cycle": 3}

    with _server(sock_dir / "c.sock", fake, set_fn=set_fn,
                 get_fn=lambda k: {"key": k, "value": 2.0}) as srv, _connect(srv.path) as s:
        assert _ask(s, b'{"cmd": "set", "key": "controller.rho", "value": 20}\n') == {
            "ok": True, "key": "controller.rho", "value": 20, "was": 1.0, "cycle": 3}
        assert _ask(s, b'{"cmd": "set", "key": "nope", "value": 1}\n') == {
            "ok": False, "error": "no such key"}
        for bad, needle in ((b'{"cmd": "set", "key": "a.b"}', 'needs "value"'),
                            (b'{"cmd": "set", "key": 3, "value": 1}', 'needs "key"'),
                            (b'{"cmd": "set", "key": "a.b", "value": [1]}', "finite number"),
                            (b'{"cmd": "get"}', 'needs "key"')):
            r = _ask(s, bad + b"\n")
            assert r["ok"] is False and needle in r["error"], r
        assert _ask(s, b'{"cmd": "get", "key": "x.y"}\n') == {"ok": True, "key": "x.y",
                                                              "value": 2.0}
    assert got == [("controller.rho", 20), ("nope", 1)]


# --------------------------------------------------------------------------- client, CLI


def test_request_without_daemon(sock_dir: Path) -> None:
    path = sock_dir / "none.sock"
    with pytest.raises(DaemonSocketMissingError) as info:
        request(path, {"cmd": "status"})
    assert isinstance(info.value, FileNotFoundError)
    assert isinstance(info.value, NoDaemonError)
    assert str(info.value).startswith(f"no maglev-rt daemon listening on {path}")


def test_exception_tree() -> None:
    assert issubclass(DaemonNotListeningError, ConnectionRefusedError)
    assert issubclass(DaemonNotListeningError, NoDaemonError)
    assert issubclass(NoDaemonError, ControlSocketError)
    assert issubclass(ControlSocketError, OSError)
    assert issubclass(PathNotSocketError, FileExistsError)


def test_client_does_not_need_the_server() -> None:
    import subprocess
    import sys

    code = ("import sys, maglev_rt.services.control_client; "
            "sys.exit('maglev_rt.services.control_server' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], timeout=60).returncode == 0


def test_format_status_is_aligned() -> None:
    text = format_status({"state": "running", "y_v": 0.123456789, "lateness_us": {"p99": 80.5},
                          "faults": [], "ok": True, "x": None})
    assert text.splitlines() == [
        "state:           running",
        "y_v:             0.123457",
        "lateness_us.p99: 80.5",
        "faults:          []",
        "ok:              true",
        "x:               -",
    ]
    assert format_status({}) == ""


def test_ctl_status(server: ControlSocketServer, capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl_main(["status"], server.path) == EXIT_OK
    out = capsys.readouterr().out.splitlines()
    assert "state:           running" in out
    assert "lateness_us.p99: 80.5" in out
    assert ctl_main(["status", "--json"], server.path) == EXIT_OK
    assert json.loads(capsys.readouterr().out)["status"]["r_v"] == 0.5
    assert ctl_main(["--json", "status"], server.path) == EXIT_OK
    assert json.loads(capsys.readouterr().out)["ok"] is True


def test_ctl_setpoint_and_stop(server: ControlSocketServer, fake: Fake,
                               capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl_main(["setpoint", "0.75"], server.path) == EXIT_OK
    assert "accepted" in capsys.readouterr().out
    assert ctl_main(["setpoint", "9"], server.path) == EXIT_REFUSED
    err = capsys.readouterr().err
    assert "setpoint refused: r_v = 9.0 V outside the output limits" in err
    assert ctl_main(["stop"], server.path) == EXIT_OK
    assert fake.setpoints == [0.75]
    assert fake.stops == 1


@pytest.mark.parametrize("argv", [[], ["bogus"], ["setpoint"], ["setpoint", "abc"],
                                  ["setpoint", "nan"], ["setpoint", "inf"],
                                  ["setpoint", "1", "2"], ["status", "--timeout", "0"]])
def test_ctl_usage_errors(server: ControlSocketServer, fake: Fake, argv: list[str],
                          capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl_main(argv, server.path) == EXIT_USAGE
    assert "usage: maglev-rt ctl" in capsys.readouterr().err
    assert fake.setpoints == [] and fake.stops == 0


def test_ctl_help_is_exit_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert ctl_main(["--help"], "/nonexistent.sock") == EXIT_OK
    assert "setpoint" in capsys.readouterr().out


def test_ctl_no_daemon(sock_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = os.fspath(sock_dir / "none.sock")
    assert ctl_main(["status"], path) == EXIT_NO_DAEMON
    assert f"no maglev-rt daemon listening on {path}" in capsys.readouterr().err


def test_ctl_socket_override(server: ControlSocketServer) -> None:
    assert ctl_main(["status", "--socket", server.path], "/nonexistent.sock") == EXIT_OK
