"""The audit trail: control requests, fallback bursts and telemetry drops as events
(README, "Audit trail"), appended to the supervisor's ``events`` from threads other than
the control thread: :meth:`Audit.ctl` (socket threads), :meth:`Audit.scan` (status thread,
and once after the loop) and the telemetry drain (:func:`append_event`).

Every request's event names its sender (pid, uid, process name); read-only requests that
succeed (``status``, ``get``: a monitoring script's polls) are counted, not logged. An
accepted ``set`` is a ``config`` event (``ctl set KEY = VALUE (was OLD), in force from
cycle K``): with the static ``/config`` of the recording, these events are its config
history (:func:`config_history`).
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable
from typing import Any

import numpy as np

from maglev_rt.control.qp import PATH_FALLBACK
from maglev_rt.runtime.deadline import REASON_NAMES
from maglev_rt.runtime.supervisor import STATE_NAMES, Event

#: Summary counter name of each event kind (``event_counts`` of ``--stats-json``).
COUNT_NAMES = {"state": "state_changes", "fault": "faults", "stop": "stops",
               "ctl": "ctl_accepted", "setpoint": "ctl_accepted", "config": "ctl_accepted",
               "refused": "ctl_refused",
               "fallback": "fallback_bursts", "telemetry": "drop_bursts", "info": "info"}


def event_counts(events: Iterable[Event]) -> dict[str, int]:
    """Events counted by what they are (every name of :data:`COUNT_NAMES`, zeros too)."""
    c = Counter(COUNT_NAMES.get(e.kind, e.kind) for e in events)
    return {name: int(c.get(name, 0)) for name in dict.fromkeys(COUNT_NAMES.values())}


def append_event(session: Any, kind: str, reason: str, cycle: int | None = None,
                 t_s: float | None = None) -> None:
    """Append an event from a thread other than the control thread (no state change).

    ``cycle``/``t_s`` default to the last published row (the loop's "now")."""
    sup = session.supervisor
    st = session.stats
    if cycle is None or t_s is None:
        n = st.count
        if n:
            i = (n - 1) % st.capacity
            cycle, t_s = int(st.col["cycle"][i]), float(st.col["t_s"][i])
        else:
            cycle, t_s = 0, 0.0
    name = STATE_NAMES[sup.state]
    sup.events.append(Event(int(cycle), float(t_s), kind, name, name, reason))


class Audit:
    """Turns what happens off the control thread into events (see the module doc).

    Parameters
    ----------
    session : the running :class:`~maglev_rt.runtime.session.Session`, or ``None`` until
        it exists (requests before that are kept and added once it is set).
    """

    def __init__(self, session: Any = None) -> None:
        self.session = session
        self._pending: list[tuple[str, str]] = []
        self._scanned = 0
        self._burst_start = -1
        self.fallback_cycles = 0
        self.polls = 0  # accepted status/get requests (counted, not logged)
        self.last: dict[str, str] = {}  # "setpoint", "set" -> what was asked, when, by whom

    def attach(self, session: Any) -> None:
        """The session now exists: add the requests that came before."""
        self.session = session
        for kind, text in self._pending:
            append_event(session, kind, text)
        self._pending.clear()

    def ctl(self, cmd: str, request: dict[str, Any] | None, reply: dict[str, Any],
            peer: tuple[Any, ...] | None = None) -> None:
        """One control request and its answer (called on the socket thread); ``peer`` is
        the sender's ``(pid, uid, gid[, comm])``, appended as ``[pid P, uid U, comm]``."""
        ok = bool(reply.get("ok"))
        if ok and cmd in ("status", "get"):
            self.polls += 1
            return
        args = "".join(f" {k}={v!r}" for k, v in (request or {}).items() if k != "cmd")
        what = f"ctl {cmd}{args}" if cmd else "ctl request"
        if ok and cmd == "set":
            kind, text = "config", (f"ctl set {reply['key']} = {reply['value']!r} (was "
                                    f"{reply['was']!r}), in force from cycle {reply['cycle']}")
        elif ok:
            kind, text = "ctl", f"{what}: accepted"
        else:
            kind, text = "refused", f"{what}: refused: {reply.get('error', 'refused')}"
        who = "" if peer is None else f"pid {peer[0]}, uid {peer[1]}" + (
            f", {peer[3]}" if len(peer) > 3 and peer[3] else "")
        if ok and cmd in ("setpoint", "set"):
            t_s = self._now_s()
            self.last[cmd] = (text.removeprefix("ctl ")
                              + (f" at t = {t_s:.3f} s" if t_s is not None else "")
                              + (f" by {who}" if who else ""))
        if who:
            text += f" [{who}]"
        if self.session is None:
            self._pending.append((kind, text))
        else:
            append_event(self.session, kind, text)

    def status(self) -> dict[str, Any]:
        """What ``ctl status`` adds: the last setpoint change and the last ``set`` (what,
        when, who), and the polls counted so far."""
        return {"last_setpoint": self.last.get("setpoint", "-"),
                "last_set": self.last.get("set", "-"), "status_polls": self.polls}

    def _now_s(self) -> float | None:
        st = getattr(self.session, "stats", None)
        if st is None or not st.count:
            return None
        return float(st.col["t_s"][(st.count - 1) % st.capacity])

    def scan(self, final: bool = False) -> None:
        """Read the rows published since the last scan; one event per fallback burst (a
        burst still going on is reported when it ends, or at the ``final`` scan)."""
        s = self.session
        if s is None:
            return
        st = s.stats
        n = st.count
        lo = max(self._scanned, n - st.capacity + 1, 0)
        if lo > self._scanned and self._burst_start >= 0:  # rows lost: close the burst
            self._end_burst(self._scanned - 1)
        if n > lo:
            idx = np.arange(lo, n) % st.capacity
            fall = st.col["qp_path"][idx] == PATH_FALLBACK
            self.fallback_cycles += int(fall.sum())
            # burst edges: starts where fall goes 0->1, ends where 1->0
            prev = np.array([self._burst_start >= 0])
            edges = np.flatnonzero(np.diff(np.concatenate((prev, fall)).astype(np.int8)))
            for e in edges:
                k = lo + int(e)
                if fall[e]:
                    self._burst_start = k
                else:
                    self._end_burst(k - 1)
        self._scanned = n
        if final and self._burst_start >= 0:
            self._end_burst(n - 1)

    def _end_burst(self, last: int) -> None:
        s = self.session
        st = s.stats
        first = self._burst_start
        self._burst_start = -1
        lo = max(first, st.count - st.capacity + 1)
        idx = np.arange(lo, last + 1) % st.capacity
        reasons = Counter(_reason_name(int(c)) for c in st.col["miss"][idx])
        i0 = first % st.capacity
        n = last - first + 1
        why = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
        append_event(s, "fallback", f"fallback burst: {n} cycle{'s' if n != 1 else ''} "
                     f"(cycles {first}-{last}; {why})", cycle=first,
                     t_s=float(st.col["t_s"][i0]))


def _reason_name(code: int) -> str:
    return REASON_NAMES[code] if 0 < code < len(REASON_NAMES) else "bad_sample"


def config_history(events: Iterable[tuple[Any, ...]]) -> list[tuple[int, str, str]]:
    """``(cycle, key, value)`` of every accepted ``ctl set``, in order, from a recording's
    ``/events`` (:attr:`~maglev_rt.services.recording.Recording.events`: ``(t_s, cycle,
    level, text)``); the value as the event printed it (its ``repr``)."""
    out = []
    for ev in events:
        m = _SET_RE.search(str(ev[-1]))
        if m:
            out.append((int(m.group(4)), m.group(1), m.group(2)))
    return out


_SET_RE = re.compile(r"\[config\].*?ctl set (\S+) = (.+?) \(was (.+?)\), in force from "
                     r"cycle (\d+)")
