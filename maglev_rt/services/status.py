"""The daemon's running commentary: events as they happen, a status line, the summary.

Runs on its own thread (:class:`StatusThread`), never on the control thread: it reads the
statistics ring and the supervisor's event list, which the loop fills anyway.

The status line (one per ``loop.status_interval_s``, unless ``--quiet``) and the summary
count the same things under the same names; what each name counts: README, "Status".
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from maglev_rt.runtime.supervisor import STATE_NAMES
from maglev_rt.services.audit import Audit
from maglev_rt.services.output import ERROR, INFO, WARNING, Output
from maglev_rt.services.telemetry_writer import LEVELS, event_text

_LEVEL = {"INFO": INFO, "WARN": WARNING, "ERROR": ERROR}
_POLL_S = 0.25  # how often events are printed and fallback bursts looked for, s


class EventPrinter:
    """Prints the supervisor's events it has not printed yet."""

    def __init__(self, session: Any, out: Output) -> None:
        self.session = session
        self.out = out
        self.printed = 0

    def flush(self) -> None:
        ev = self.session.supervisor.events
        n = len(ev)
        for e in ev[self.printed:n]:
            self.out.log(_LEVEL[LEVELS.get(e.kind, "INFO")],
                         f"[{e.t_s:8.3f} s] " + event_text(e.kind, e.state_from, e.state_to,
                                                            e.reason),
                         kind="event", event=e.kind, t_s=e.t_s, cycle=e.cycle,
                         state_from=e.state_from, state_to=e.state_to, reason=e.reason)
        self.printed = n


class StatusThread(threading.Thread):
    """Every 0.25 s: fallback bursts found (:meth:`Audit.scan`) and new events printed;
    every ``interval_s``: a status line (unless ``status_lines`` is false)."""

    def __init__(self, session: Any, audit: Audit, out: Output, interval_s: float,
                 status_lines: bool = True) -> None:
        super().__init__(name="maglev-status", daemon=True)
        self.session = session
        self.audit = audit
        self.out = out
        self.events = EventPrinter(session, out)
        self.interval_s = interval_s
        self.status_lines = status_lines
        self.poll_s = min(_POLL_S, interval_s)
        self.stop_event = threading.Event()
        self._last_row = 0

    def run(self) -> None:
        ticks = max(1, round(self.interval_s / self.poll_s))
        k = 0
        while not self.stop_event.wait(self.poll_s):
            self.audit.scan()
            self.events.flush()
            k += 1
            if self.status_lines and k % ticks == 0:
                self.status_line()

    def stop(self) -> None:
        """End the thread (its last events are printed by the caller's final flush)."""
        self.stop_event.set()
        self.join(5.0)

    def status_line(self) -> None:
        s = self.session
        st = s.stats
        n = st.count
        if n == 0:
            return
        lo = max(self._last_row, n - st.capacity + 1)
        late = st.rows("lateness_us", lo, n)
        self._last_row = n
        i = (n - 1) % st.capacity
        c = st.col
        p99 = float(np.percentile(late, 99)) if late.size else math.nan
        f = {"t_s": float(c["t_s"][i]), "state": STATE_NAMES[int(c["state"][i])],
             "y_v": float(c["y_v"][i]), "r_v": float(c["r_v"][i]), "u_v": float(c["u_v"][i]),
             "lateness_p99_us": p99, "deadline_misses": s.deadline_misses,
             "fallbacks": self.audit.fallback_cycles,
             "skipped_periods": int(s.loop.skipped_periods)}
        self.out.info(f"[{f['t_s']:8.3f} s] {f['state']:<9} y={f['y_v']:+.3f} V "
                      f"r={f['r_v']:+.3f} V u={f['u_v']:+.3f} V lateness_p99={p99:.0f} us "
                      f"deadline_misses={f['deadline_misses']} fallbacks={f['fallbacks']} "
                      f"skipped_periods={f['skipped_periods']}", kind="status", **f)


def summary_text(summary: dict[str, Any]) -> str:
    """The end-of-run summary for a person (the same names as the status line)."""
    lat, cyc, qp = summary["lateness_us"], summary["cycle_us"], summary["qp_us"]
    rms = summary["rms_tracking_error_v"]
    ev = summary.get("event_counts", {})
    paths = ", ".join(f"{k} {v}" for k, v in summary["qp_paths"].items())
    falls = ", ".join(f"{k} {v}" for k, v in summary["fallbacks"].items() if v) or "none"
    counted = ", ".join(f"{k} {v}" for k, v in ev.items() if k != "info")
    return (
        f"  {summary['cycles']} cycles in {summary['duration_s']:.2f} s, final state "
        f"{summary['final_state']}, faults: {'; '.join(summary['faults']) or 'none'}\n"
        f"  lateness us p50/p99/max {lat['p50']:.1f}/{lat['p99']:.1f}/{lat['max']:.1f}; "
        f"cycle us {cyc['p50']:.1f}/{cyc['p99']:.1f}/{cyc['max']:.1f}; "
        f"qp us {qp['p50']:.1f}/{qp['p99']:.1f}/{qp['max']:.1f}\n"
        + (f"  sample to command us p50/p99/max {s2c['p50']:.1f}/{s2c['p99']:.1f}/"
           f"{s2c['max']:.1f} ({summary.get('clock_source', '?')} clock)\n"
           if (s2c := summary.get("sample_to_command_us")) else "")
        + f"  qp paths: {paths}\n"
        f"  deadline_misses={summary['deadline_misses']} "
        f"fallbacks={sum(summary['fallbacks'].values())} ({falls}) "
        f"skipped_periods={summary['skipped_periods']}; rms tracking error "
        + (f"{rms * 1e3:.2f} mV" if rms is not None else "n/a")
        + (f"\n  events: {counted}" if counted else "")
        + (f"; ctl status polls {summary['ctl_status_polls']} (counted, not logged)"
           if summary.get("ctl_status_polls") else ""))
