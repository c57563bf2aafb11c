"""Bounded memory: the statistics ring is a rolling window, the summary streams, the
supervisor's events are a ring that counts what it dropped; a long run stays flat."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from maglev_rt.config import Config, with_overrides
from maglev_rt.runtime.session import build_session, summarise
from maglev_rt.runtime.stats import MAX_WINDOW_ROWS, LogHistogram
from maglev_rt.runtime.supervisor import Event, EventLog


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def test_stats_ring_is_a_bounded_window() -> None:
    for duration, rows in ((None, MAX_WINDOW_ROWS), (86400.0, MAX_WINDOW_ROWS), (10.0, 4000)):
        s = build_session(Config(), "virtual", duration)
        assert s.stats.capacity == rows
        s.device.close()


def test_event_log_is_a_bounded_ring_counting_drops() -> None:
    log = EventLog(4)
    for k in range(10):
        log.append(Event(k, k * 0.005, "info", "running", "running", f"e{k}"))
    assert len(log) == 4 and log.total == 10 and log.dropped == 6
    assert [e.reason for e in log] == ["e6", "e7", "e8", "e9"]
    events, missed, nxt = log.since(3)
    assert missed == 3 and nxt == 10 and [e.cycle for e in events] == [6, 7, 8, 9]


def test_streaming_percentiles_within_their_bound() -> None:
    rng = np.random.default_rng(1)
    v = np.concatenate([rng.lognormal(3.0, 1.0, 200_000), np.zeros(50)])
    h = LogHistogram()
    for part in np.array_split(v, 37):
        h.add(part)
    got = h.percentiles()
    for q, k in ((50, "p50"), (99, "p99")):
        exact = float(np.percentile(v, q))
        assert abs(got[k] - exact) <= 0.005 * exact, (k, got[k], exact)
    assert got["max"] == v.max()


@pytest.mark.slow
def test_long_virtual_run_without_duration_keeps_memory_flat() -> None:
    """A virtual run without a duration, its ring lapped many times, stopped by a stop
    request: the resident set between cycle 20,000 and 80,000 stays flat (the old 1<<20-row
    ring grew ~9.5 MB over those cycles as its pages were touched), and the summary still
    covers every cycle (streaming percentiles, counts)."""
    cfg = with_overrides(Config(), {"reference.repeat": True})
    s = build_session(cfg, "virtual", None, stats_capacity=4096)
    t = threading.Thread(target=s.run)
    t.start()
    marks = []
    for at in (20_000, 80_000):
        while s.stats.count < at and t.is_alive():
            time.sleep(0.05)
        marks.append(_rss_bytes())
    s.loop.stop_request = "test stop"
    t.join(120)
    assert not t.is_alive()
    growth = marks[1] - marks[0]
    assert growth < 2 * 1024 * 1024, f"RSS grew {growth} bytes over 60,000 cycles"
    d = summarise(s)
    assert d["cycles"] == s.stats.count > 80_000 and d["summary_lost_rows"] == 0
    assert sum(d["qp_paths"].values()) >= d["cycles"] - 1000
    assert d["stop_reason"] == "test stop" and d["events_dropped"] == 0
    assert 0 < d["qp_us"]["p50"] <= d["qp_us"]["p99"] <= d["qp_us"]["max"]
