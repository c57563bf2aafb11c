"""The control socket's request protocol: one JSON object per line in, one per line out.

::

    {"cmd": "status"}                 -> {"ok": true, "status": {...}}
    {"cmd": "setpoint", "r_v": 0.5}   -> {"ok": true}  or  {"ok": false, "error": "..."}
    {"cmd": "stop"}                   -> {"ok": true}
    {"cmd": "set", "key": "controller.rho", "value": 20}
                                      -> {"ok": true, "key": ..., "value": 20, "was": 1.0,
                                          "cycle": 1234}  or  {"ok": false, "error": ...}
    {"cmd": "get", "key": "controller.rho"} -> {"ok": true, "key": ..., "value": 20, ...}

:class:`RequestHandler` validates one request line and calls a callback only when it is
valid; anything malformed gets ``{"ok": false, "error": "<what was wrong>"}``. Each command
is one entry of its ``commands`` table (the keys it takes, the method answering it);
``set`` and ``get`` are there when the daemon gives their callbacks. No I/O here: the transport
(:mod:`maglev_rt.services.control_server`) hands it lines and sends what it returns
(:func:`encode`).
"""

from __future__ import annotations

import difflib
import enum
import json
import logging
import math
from collections.abc import Callable
from typing import Any, NamedTuple

_log = logging.getLogger(__name__)


class Peer(NamedTuple):
    """Who is on the other end of a connection (``SO_PEERCRED``, at connect time; ``comm``
    the process name from ``/proc/PID/comm``, ``""`` where it cannot be read)."""

    pid: int
    uid: int
    gid: int
    comm: str = ""

    def __str__(self) -> str:
        return f"pid {self.pid}, uid {self.uid}" + (f", {self.comm}" if self.comm else "")


AuditFn = Callable[[str, dict[str, Any] | None, dict[str, Any], Peer | None], None]
FieldsFn = Callable[..., dict[str, Any] | str]


class RequestHandler:
    """Validates request lines and calls the daemon's callbacks.

    Parameters
    ----------
    status_fn : callable
        ``status_fn() -> dict``: a JSON-able snapshot (numpy scalars and arrays, enums and
        non-finite floats are converted; NaN and inf become ``null``).
    setpoint_fn : callable
        ``setpoint_fn(r_v) -> None | str``: called with a finite float; returns None when
        the setpoint is accepted, else the message saying why it is refused.
    stop_fn : callable
        ``stop_fn() -> None``: asks the daemon to stop.
    set_fn, get_fn : callable, optional
        ``set_fn(key, value) -> dict | str`` (``value`` a finite number, a boolean or a
        string) and ``get_fn(key) -> dict | str``: the reply's fields, or why it is refused.
    audit_fn : callable, optional
        ``audit_fn(cmd, request, reply, peer)`` after every request, valid or not: ``cmd``
        is ``""`` when the request did not name a known command, ``request`` the parsed
        object (``None`` if it did not parse), ``reply`` the answer, ``peer`` the
        :class:`Peer` that sent it (``None`` if unknown).

    Callback exceptions are caught, logged and answered as errors (counted in
    ``callback_failures``).
    """

    def __init__(self, status_fn: Callable[[], dict[str, Any]],
                 setpoint_fn: Callable[[float], str | None], stop_fn: Callable[[], None],
                 audit_fn: AuditFn | None = None, set_fn: FieldsFn | None = None,
                 get_fn: FieldsFn | None = None) -> None:
        self._status_fn, self._setpoint_fn, self._stop_fn = status_fn, setpoint_fn, stop_fn
        self._audit_fn = audit_fn
        self.callback_failures = 0
        #: cmd -> (the keys it takes besides "cmd", the method answering the request)
        self.commands: dict[str, tuple[tuple[str, ...],
                                       Callable[[dict[str, Any]], dict[str, Any]]]] = {
            "status": ((), self._status), "setpoint": (("r_v",), self._setpoint),
            "stop": ((), lambda _: self._call("stop_fn", self._stop_fn))}
        if set_fn is not None:
            self.commands["set"] = (("key", "value"), lambda m: self._fields(m, set_fn))
        if get_fn is not None:
            self.commands["get"] = (("key",), lambda m: self._fields(m, get_fn))

    def handle(self, line: bytes, peer: Peer | None = None) -> dict[str, Any]:
        """Parse and validate one request line; call a callback only when it is valid;
        then tell ``audit_fn``."""
        ctx: dict[str, Any] = {}
        reply = self._handle(line, ctx)
        if self._audit_fn is not None:
            try:
                self._audit_fn(ctx.get("cmd", ""), ctx.get("msg"), reply, peer)
            except Exception as exc:
                self._failed("audit_fn", exc)
        return reply

    def _handle(self, line: bytes, ctx: dict[str, Any]) -> dict[str, Any]:
        try:
            text = line.decode("utf-8").strip()
        except UnicodeDecodeError:
            return error_reply("request is not valid UTF-8")
        if not text:
            return error_reply('empty request; send a JSON object such as {"cmd": "status"}')
        try:
            msg = json.loads(text)
        except RecursionError:
            return error_reply("request is not valid JSON: nested too deeply")
        except ValueError as exc:
            return error_reply(f"request is not valid JSON: {exc}")
        if not isinstance(msg, dict):
            return error_reply(f"request must be a JSON object, got {_json_type(msg)}")
        names = _choices(self.commands)
        if "cmd" not in msg:
            return error_reply(f'missing key "cmd"; expected one of {names}')
        cmd = msg["cmd"]
        if not isinstance(cmd, str):
            return error_reply(f'"cmd" must be a string, got {_json_type(cmd)}')
        if cmd not in self.commands:
            return error_reply(f'unknown cmd "{cmd}"; expected one of {names}'
                               + _did_you_mean(cmd, self.commands))
        ctx["cmd"], ctx["msg"] = cmd, msg
        keys, answer = self.commands[cmd]
        allowed = ("cmd", *keys)
        for k in msg:
            if k not in allowed:
                return error_reply(f'unknown key "{k}" for cmd "{cmd}"; it takes'
                                   f" {_choices(allowed)}" + _did_you_mean(k, allowed))
        return answer(msg)

    def _status(self, _msg: dict[str, Any]) -> dict[str, Any]:
        try:
            status = self._status_fn()
            if not isinstance(status, dict):
                raise TypeError(f"returned {type(status).__name__}, expected a dict")
            return {"ok": True, "status": _jsonable(status)}
        except Exception as exc:
            return self._failed("status_fn", exc)

    def _setpoint(self, msg: dict[str, Any]) -> dict[str, Any]:
        if "r_v" not in msg:
            return error_reply('setpoint needs "r_v", the new reference in V')
        r_v = msg["r_v"]
        if isinstance(r_v, bool) or not isinstance(r_v, int | float):
            return error_reply(f'"r_v" must be a number (V), got {_json_type(r_v)}'
                               f" {json.dumps(r_v)[:40]}")
        try:
            r = float(r_v)
        except OverflowError:
            return error_reply('"r_v" is out of the range of a float')
        if not math.isfinite(r):
            return error_reply(f'"r_v" must be a finite number (V), got {r}')
        return self._call("setpoint_fn", self._setpoint_fn, r)

    def _fields(self, msg: dict[str, Any], fn: FieldsFn) -> dict[str, Any]:
        """``set``/``get``: a string ``key`` (and for ``set`` a scalar ``value``), then ``fn``."""
        cmd = msg["cmd"]
        key = msg.get("key")
        if not isinstance(key, str) or not key:
            return error_reply(f'{cmd} needs "key", a config key such as "controller.rho"')
        args: tuple[Any, ...] = (key,)
        if cmd == "set":
            if "value" not in msg:
                return error_reply('set needs "value", the new value of the key')
            v = msg["value"]
            if not isinstance(v, bool | int | float | str) or (
                    isinstance(v, float) and not math.isfinite(v)):
                return error_reply(f'"value" must be a finite number, a boolean or a string, '
                                   f"got {_json_type(v)}")
            args = (key, v)
        try:
            out = fn(*args)
        except Exception as exc:
            return self._failed(f"{cmd}_fn", exc)
        if isinstance(out, str):
            return error_reply(out)
        return {"ok": True, **_jsonable(out)}

    def _call(self, name: str, fn: Callable[..., str | None], *args: Any) -> dict[str, Any]:
        try:
            refused = fn(*args)
        except Exception as exc:
            return self._failed(name, exc)
        return {"ok": True} if refused is None else error_reply(str(refused) or "refused")

    def _failed(self, name: str, exc: Exception) -> dict[str, Any]:
        self.callback_failures += 1
        _log.warning("control socket: %s failed: %r", name, exc, exc_info=True)
        return error_reply(f"{name} failed: {type(exc).__name__}: {exc}")


def error_reply(msg: str) -> dict[str, Any]:
    return {"ok": False, "error": msg}


def encode(reply: dict[str, Any]) -> bytes:
    return (json.dumps(reply, allow_nan=False) + "\n").encode("utf-8")


def _json_type(v: Any) -> str:  # v came from json.loads
    return {type(None): "null", bool: "a boolean", int: "a number", float: "a number",
            str: "a string", list: "an array"}.get(type(v), "an object")


def _choices(names: Any) -> str:
    return ", ".join(f'"{n}"' for n in names)


def _did_you_mean(word: str, names: Any) -> str:
    close = difflib.get_close_matches(word, list(names), n=1, cutoff=0.6)
    return f' (did you mean "{close[0]}"?)' if close else ""


def _jsonable(obj: Any, depth: int = 0) -> Any:
    """A strict-JSON copy: numpy values via tolist(), enums by value/name, NaN/inf -> None."""
    if depth > 32:
        raise TypeError("status is nested more than 32 levels deep")
    if isinstance(obj, enum.Enum):
        return obj.value if isinstance(obj.value, str) else obj.name
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {(k.name if isinstance(k, enum.Enum) else str(k)): _jsonable(v, depth + 1)
                for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v, depth + 1) for v in obj]
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return _jsonable(tolist(), depth + 1)
    raise TypeError(f"{type(obj).__name__} value in status is not JSON-serializable")
