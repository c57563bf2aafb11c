"""The daemon's output (colour, JSON, closed pipes) and the audit trail's own events."""

from __future__ import annotations

import io
import json
import os
from types import SimpleNamespace

import numpy as np

from maglev_rt.config import Config, with_overrides
from maglev_rt.control.qp import INFEASIBLE, PiqpSolver
from maglev_rt.runtime.session import build_session
from maglev_rt.runtime.stats import CycleStats
from maglev_rt.runtime.supervisor import EventLog
from maglev_rt.services.audit import Audit, event_counts
from maglev_rt.services.output import Output
from maglev_rt.services.status import EventPrinter, summary_text
from maglev_rt.services.telemetry import Telemetry


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_colour_only_on_a_terminal(monkeypatch: object) -> None:
    os.environ.pop("NO_COLOR", None)
    plain_out, plain_err = io.StringIO(), io.StringIO()
    Output(out=plain_out, err=plain_err).error("fault: sensor")
    assert plain_err.getvalue() == "maglev-rt: error: fault: sensor\n"  # journald: plain
    tty = _Tty()
    o = Output(out=tty, err=tty)
    o.warning("fallback burst")
    o.info("running")
    assert "\x1b[33mwarning\x1b[0m" in tty.getvalue()
    assert "maglev-rt: running\n" in tty.getvalue()  # INFO lines carry no colour
    os.environ["NO_COLOR"] = "1"
    try:
        tty2 = _Tty()
        Output(out=tty2, err=tty2).error("x")
        assert "\x1b" not in tty2.getvalue()
    finally:
        del os.environ["NO_COLOR"]


def test_json_lines_and_no_text_tables() -> None:
    out = io.StringIO()
    o = Output("json", out=out, err=out)
    o.info("hello", kind="start", config=None, period_s=0.005)
    o.error("bad", kind="event", reason="sensor")
    o.text("  a table for people")
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert [x["level"] for x in lines] == ["info", "error"]
    assert lines[0]["kind"] == "start" and lines[0]["period_s"] == 0.005 and lines[0]["ts"]


def test_a_closed_stream_is_silenced_not_raised() -> None:
    r, w = os.pipe()
    os.close(r)
    f = os.fdopen(w, "w")
    o = Output(out=f, err=f)
    for _ in range(3):
        o.info("x" * 1000)  # EPIPE: swallowed, the fd now points at /dev/null
    f.close()


class _FailingSolver(PiqpSolver):
    """piqp that fails on calls ``first`` .. ``first + n - 1``."""

    def __init__(self, first: int, n: int) -> None:
        super().__init__()
        self.first, self.n, self.calls = first, n, 0

    def solve(self) -> int:
        st = super().solve()
        self.calls += 1
        if self.first <= self.calls < self.first + self.n:
            self.status = st = INFEASIBLE
        return st


def test_fallback_burst_is_one_event_with_its_length_and_reasons() -> None:
    cfg = with_overrides(Config(), {"deadline.fault_after_misses": 20})
    s = build_session(cfg, "virtual", 1.0, solver=_FailingSolver(100, 5))
    audit = Audit(s)
    s.run()
    audit.scan()
    audit.scan(final=True)  # twice: nothing is reported twice
    bursts = [e for e in s.supervisor.events if e.kind == "fallback"]
    assert len(bursts) == 1, s.supervisor.events
    assert "5 cycles" in bursts[0].reason and "qp_failed 5" in bursts[0].reason
    assert audit.fallback_cycles == 5
    counts = event_counts(s.supervisor.events)
    assert counts["fallback_bursts"] == 1 and counts["faults"] == 0


def test_burst_split_across_scans_is_reported_once() -> None:
    st = CycleStats(64)
    sup = SimpleNamespace(events=[], state=1)
    s = SimpleNamespace(stats=st, supervisor=sup)
    audit = Audit(s)
    path = [0] * 10 + [2] * 6 + [0] * 4 + [2] * 3

    def publish(k: int) -> None:
        for _ in range(k):
            i = st.count % st.capacity
            st.col["cycle"][i] = st.count
            st.col["t_s"][i] = st.count * 0.005
            st.col["qp_path"][i] = path[st.count]
            st.col["miss"][i] = 1
            st.count += 1

    publish(12)
    audit.scan()  # inside the first burst
    publish(11)
    audit.scan(final=True)  # the second burst is open at the end
    texts = [e.reason for e in sup.events]
    assert len(texts) == 2 and "6 cycles (cycles 10-15; qp_late 6)" in texts[0]
    assert "3 cycles (cycles 20-22" in texts[1] and audit.fallback_cycles == 9


def test_drop_burst_is_an_event_in_the_trail() -> None:
    st = CycleStats(16)
    session = SimpleNamespace(cfg=Config(), stats=st,
                              supervisor=SimpleNamespace(events=EventLog(), state=1))
    tel = Telemetry(session, record_path=False, grpc=False, ring_capacity=8)
    sent: list[tuple[object, ...]] = []
    tel._transport = SimpleNamespace(send=sent.append, pid=0)  # type: ignore[assignment]
    tel._ready = True
    tel.session, tel.stats, tel.events = session, st, session.supervisor.events
    for _ in range(25):
        i = st.count % st.capacity
        st.col["cycle"][i] = st.count
        st.count += 1
    tel._drain()
    ev = session.supervisor.events
    assert len(ev) == 1 and ev[0].kind == "telemetry" and "17 rows dropped" in ev[0].reason
    assert any(m[0] == "events" for m in sent)  # sent to /events in the same drain
    out = io.StringIO()
    EventPrinter(session, Output(out=out, err=out)).flush()
    assert "warning" in out.getvalue() and "[telemetry]" in out.getvalue()


def test_summary_text_uses_the_status_line_names() -> None:
    s = build_session(Config(), "virtual", 0.3)
    s.run()
    from maglev_rt.runtime.session import summarise

    d = summarise(s)
    d["event_counts"] = event_counts(s.supervisor.events)
    text = summary_text(d)
    for name in ("deadline_misses=", "fallbacks=", "skipped_periods="):
        assert name in text
    assert np.isfinite(d["lateness_us"]["p99"])
