"""The benchmark harness in a tiny configuration: structure of the JSON, errors computed.

No timing is asserted (the numbers depend on the machine and its load); only that every
piece runs, the documented keys are there, and accuracy is measured against a reference
that is itself checked here.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from maglev_rt.control.qp import INFEASIBLE, SOLVED, QpData
from tests.conftest import STRICT, inherited_state, missing, restore_inherited_state
from tools import bench, bench_loop, qp_sequence
from tools.bench_exact import ExactReference, bareiss_adjugate
from tools.bench_loop import cyclictest_available, hist_pct
from tools.bench_report import BEGIN, END, render_markdown
from tools.bench_solvers import SOLVERS, DaqpDirect, available, references
from tools.qpoases_hot import QpoasesHot
from tools.qpoases_hot import missing as qpoases_missing

REQUIRED = ("maglev_rt", "piqp", "daqp", "osqp", "quadprog", "cvxpy")
ROOT = Path(__file__).resolve().parents[1]


#: The time ``cyclictest`` may take here: ``CT_TIMEOUT_PER_S`` per second of its ``-D``
#: duration plus ``CT_TIMEOUT_SLACK_S``. The bench itself allows ``-D`` + 30 s (and 10 s for
#: ``--help``), enough on a quiet machine; on a loaded 2-core CI machine the start (``-m``
#: locks its memory) and the 20,000-line histogram it prints for Python to parse can take
#: far longer, and a timeout would only say that the machine was busy.
CT_TIMEOUT_PER_S = 10.0
CT_TIMEOUT_SLACK_S = 240.0


def cyclictest_timeout_s(cmd: list[str]) -> float:
    """The timeout allowed here for the ``cyclictest`` command ``cmd`` (see above)."""
    seconds = float(cmd[cmd.index("-D") + 1]) if "-D" in cmd else 0.0
    return CT_TIMEOUT_PER_S * seconds + CT_TIMEOUT_SLACK_S


class PatientSubprocess:
    """``subprocess`` for the bench's modules, with a generous timeout for ``cyclictest``
    (:func:`cyclictest_timeout_s`, never shorter than the bench's); anything else as is."""

    def __getattr__(self, name: str) -> Any:
        return getattr(subprocess, name)

    @staticmethod
    def run(cmd: Any, *args: Any, **kw: Any) -> Any:
        if isinstance(cmd, list) and cmd and os.path.basename(str(cmd[0])) == "cyclictest":
            kw["timeout"] = max(kw.get("timeout") or 0.0, cyclictest_timeout_s(cmd))
        return subprocess.run(cmd, *args, **kw)


@pytest.fixture(scope="module")
def doc() -> Iterator[dict[str, Any]]:
    """One tiny run of every part, as the JSON document (cyclictest with the timeout of
    :class:`PatientSubprocess`)."""
    state = inherited_state()
    try:
        with pytest.MonkeyPatch.context() as mp:
            for module in (bench, bench_loop):
                mp.setattr(module, "subprocess", PatientSubprocess())
            result = bench.run(bench.TINY, bench.Progress(quiet=True))
    finally:
        # a safety net: the bench's loop runs put every real-time knob back themselves
        # (realtime_knobs hands release_realtime its report); later tests start clean anyway
        restore_inherited_state(state)
    result["command"] = "test"
    yield bench._clean(result)


def test_json_has_the_documented_names(doc: dict[str, Any]) -> None:
    json.dumps(doc)  # JSON-safe (no NaN, no numpy types)
    for k in ("cpu", "cores", "kernel", "python"):
        assert doc["machine"][k], k
    names, skipped = available(SOLVERS)
    assert set(REQUIRED) <= set(names) | set(skipped)
    for name in names:
        q = doc["qp"][name]
        for k in ("median_us", "p99_us", "max_us", "iters_median", "max_err", "max_violation"):
            assert isinstance(q[k], float), (name, k)
        assert len(q["ratio_to_maglev_rt_per_round"]) == bench.TINY.qp_rounds
    seq = doc["qp_sequence"]  # a QP per period of every recording run (and of any landing)
    assert seq["qps"] >= len(qp_sequence.RUNS) * round(bench.TINY.record_s / 0.005), seq["qps"]
    assert seq["recorded_with"] == qp_sequence.RECORDED_WITH
    peers = doc["qp_peers"]  # issue 28's peer table: each run with its ratios, or why not
    assert list(peers) == list(bench.PEERS)
    for name, p in peers.items():
        assert set(p) >= {"median_ratio", "p99_ratio", "max_err", "failures"} if name in names \
            else p["skipped"] == doc["skipped_solvers"][name], name
    assert doc["tune_host"]["chosen"] in [c["name"] for c in doc["tune_host"]["candidates"]]
    for rate in ("200hz", "1000hz"):
        assert doc["loop"][rate]["tuned"]["cycles"] > 100  # tune-host's choice ran too
        e = doc["loop"][rate]["sleep-spin"]
        for k in ("first_wake_us", "period_jitter_us"):  # like for like (issue 28)
            assert set(e[k]) == {"p50", "p99", "max"}, k
        assert isinstance(e["stalls_past_period"], int) and e["intervals"] > 100
        assert set(e["lateness_us"]) == {"p50", "p99", "max"}
        assert set(e["cycle_us"]) == {"p50", "p99", "max"}
        assert isinstance(e["late_past_period"], int) and e["cycles"] > 100
        if cyclictest_available():  # CI (MAGLEV_RT_REQUIRE_ALL=1) insists on it below
            assert set(doc["cyclictest"][rate]) >= {"p50", "p99", "max", "period_jitter_us",
                                                    "stalls_past_period"}
            assert len(e["ratio_p99_to_cyclictest_per_round"]) == bench.TINY.loop_rounds
    assert [(p["N"], p["M"]) for p in doc["scaling"]] == list(bench.TINY.scaling)
    for p in doc["scaling"]:
        for name in names:
            assert set(p[name]) >= {"median_us", "max_err"}
    assert isinstance(doc["alloc_bytes_per_cycle"], float)
    assert doc["sim_speed_x_realtime"] > 0
    assert doc["targets"] and all("met" in t for t in doc["targets"])


def test_errors_are_computed_against_the_exact_optimum(doc: dict[str, Any]) -> None:
    q = doc["qp"]
    assert doc["qp_sequence"]["unverified_references"] == 0
    # exact solvers agree with the certified optimum far below the target; errors exist
    assert q["maglev_rt"]["max_err"] < 1e-9
    if "quadprog" in q:  # optional (the bench extra)
        assert q["quadprog"]["max_err"] < 1e-9
    assert doc["skipped_solvers"].keys() == set(SOLVERS) - q.keys()
    assert all(q[n]["max_err"] >= 0.0 for n in q)
    # the sequence exercises the constraints
    act = doc["qp_sequence"]["active"]
    assert act["rate"] > 0 and act["output"] > 0


def test_the_bench_ran_cyclictest_beside_the_loop(doc: dict[str, Any]) -> None:
    why = missing("cyclictest")
    if why is not None:
        if STRICT:
            pytest.fail(f"MAGLEV_RT_REQUIRE_ALL=1 and {why}", pytrace=False)
        pytest.skip(why)
    for rate in ("200hz", "1000hz"):
        assert set(doc["cyclictest"][rate]) >= {"p50", "p99", "max"}


def test_report_renders_and_keeps_the_analysis(doc: dict[str, Any], tmp_path) -> None:
    out = tmp_path / "BENCHMARKS.md"
    out.write_text(f"old\n{BEGIN}\nhand-written\n{END}\nold tables\n")
    from tools.bench_report import keep_analysis

    text = render_markdown(doc, keep_analysis(out))
    assert "hand-written" in text and "old tables" not in text
    for heading in ("## Targets", "## 1. QP solvers", "### Peers",
                    "## 3. Against the machine's floor",
                    "### Like for like", "### The wait chosen on this host",
                    "## 4. Scaling", "## 5. Allocation"):
        assert heading in text
    assert f"| CPU | {doc['machine']['cpu']} " in text
    assert "Which comparison is which" in text
    before = doc | {"targets": [t | {"value_text": "BEFORE-" + t["key"]}
                                for t in doc["targets"]]}
    from tools.bench_report import before_summary

    doc2 = doc | {"before": before_summary(before) | {"commit": "abc1234"}}
    doc2["before"]["targets"] = before["targets"]
    text = render_markdown(doc2)
    assert "before (abc1234)" in text and "BEFORE-cycle" in text and "BEFORE-sim" in text


#: Every benchmark module with a command line (issue 28: each runs on its own).
BENCH_MODULES = ("tools.bench", "tools.bench_loop", "tools.bench_solvers", "tools.bench_exact",
                 "tools.bench_can", "tools.bench_telemetry", "tools.qp_sequence",
                 "tools.bench_report")


@pytest.mark.parametrize("module", BENCH_MODULES)
def test_every_bench_module_has_a_command_line_that_helps(module: str) -> None:
    """``python -m MODULE --help`` exits 0 and says what the module measures (a usage line
    and a description, not an empty page); an unknown option exits 2, no traceback."""
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", module, "--help"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT, env=env)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: python -m {module}") and len(r.stdout) > 300, r.stdout
    bad = subprocess.run([sys.executable, "-m", module, "--no-such-option"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr


def _qpoases_or_skip() -> None:
    why = qpoases_missing()  # a skip that MAGLEV_RT_REQUIRE_ALL=1 turns into a failure
    if why is not None:
        pytest.skip(why)


def test_qpoases_hot_start_solves_the_recorded_sequence_exactly() -> None:
    """qpOASES through tools/qpoases_hot.cpp, the recorded QPs in order (init at setup,
    then one hot start each): every answer SUCCESSFUL_RETURN and within 1e-6 V of the
    certified optimum, with hot starts that changed the working set among them."""
    _qpoases_or_skip()
    data, log = qp_sequence.record_sequence(0.15)
    ref, unverified = references(data, log)
    assert unverified == 0 and len(log) > 100
    d = qp_sequence.fresh(data)
    s = QpoasesHot()
    s.setup(d)
    xs, its = np.empty((len(log), d.n)), []
    for i, rec in enumerate(log):
        qp_sequence.load(d, rec)
        assert s.solve() == SOLVED, (i, s.bench_note)
        xs[i] = s.x
        its.append(s.iterations)
    assert s.reinits == 0 and not s.failed_codes
    assert np.abs(xs - ref).max() < 1e-6
    assert max(its) > 0  # the sequence moved the working set


def test_qpoases_reports_an_infeasible_qp_and_starts_cold_after_it() -> None:
    """An infeasible row bound: INFEASIBLE with qpOASES's code in the note, the next solve
    re-inits (cold) and answers the feasible QP exactly."""
    _qpoases_or_skip()
    d = QpData(np.array([[2.0, 0.5], [0.5, 1.0]]), np.array([[1.0, 1.0]]),
               np.array([-1.0, -1.0]), np.array([1.0, np.inf]))
    d.f[:], d.lo[:], d.hi[:] = (-4.0, -4.0), -np.inf, 1.0
    s = QpoasesHot()
    s.setup(d)
    assert s.solve() == SOLVED and np.allclose(s.x, (0.25, 0.75), atol=1e-12)
    d.hi[:] = -5.0  # x1 + x2 <= -5 with x1, x2 >= -1: no point
    assert s.solve() == INFEASIBLE
    assert "infeasib" in s.bench_note.lower() and s.reinits == 0
    d.hi[:], d.f[:] = 1.0, (1.0, 1.0)
    assert s.solve() == SOLVED and s.reinits == 1
    assert np.allclose(s.x, np.linalg.solve(d.h, -d.f), atol=1e-12)  # interior optimum


def test_period_jitter_and_stalls_count_every_gap() -> None:
    """A stall anywhere in a cycle lengthens the interval to the next start: jitter and the
    stall count see it whatever the wake lateness says."""
    gaps = np.array([5000.0] * 98 + [10500.0, 4990.0])
    f = bench_loop.intervals_figures(gaps, 5000.0)
    assert f["stalls_past_period"] == 1 and f["intervals"] == 100
    assert f["period_jitter_us"]["max"] == 5500.0 and f["period_jitter_us"]["p50"] == 0.0


def test_bareiss_adjugate_is_exact() -> None:
    rng = np.random.default_rng(1)
    for n in (1, 3, 6):
        m = rng.integers(-50, 50, (n, n)).tolist()
        det, adj = bareiss_adjugate(m)
        fr = [[Fraction(v) for v in row] for row in m]
        for i, j in itertools.product(range(n), range(n)):
            s = sum(fr[i][k] * adj[k][j] for k in range(n))
            assert s == (det if i == j else 0)


def test_exact_reference_certifies_the_optimum_by_enumeration() -> None:
    """Against brute force: every active set of a small QP, the feasible KKT point is unique."""
    rng = np.random.default_rng(2)
    n = 3
    a = rng.normal(size=(n, n))
    h = a @ a.T + 0.1 * np.eye(n)
    g = rng.normal(size=(4, n))
    d = QpData(h, g, np.full(n, -0.5), np.full(n, 0.5))
    d.lo[:], d.hi[:] = -1.0, 1.0
    ref = ExactReference(d)
    dq = DaqpDirect()  # proposes the active set, as in the harness
    dq.setup(d)
    for _ in range(20):
        f = rng.normal(size=n) * 2
        lo = -rng.uniform(0.1, 1.0, 4)
        hi = rng.uniform(0.1, 1.0, 4)
        d.f[:], d.lo[:], d.hi[:] = f, lo, hi
        dq.solve()
        wrong = [((0, 1), (1, 1), (2, 1))]  # a vertex of the box: rejected unless optimal
        x, ok = ref.solve(f, lo, hi, hints=[dq.x.copy()], active_hint=dq.active_set())
        assert ok
        x_w, ok_w = ref.solve(f, lo, hi, hints=[], active_hint=list(wrong[0]))
        assert not ok_w or np.abs(x_w - x).max() < 1e-12
        # brute force in floating point: the best feasible point over all active sets
        a_all = np.vstack([np.eye(n), g])
        lo_all, hi_all = np.concatenate([d.xl, lo]), np.concatenate([d.xu, hi])
        best, best_val = None, np.inf
        for k in range(n + 1):
            for rows in itertools.combinations(range(n + 4), k):
                for sides in itertools.product((-1, 1), repeat=k):
                    aw = a_all[list(rows)]
                    bw = np.array([hi_all[r] if s > 0 else lo_all[r] for r, s in zip(rows, sides, strict=True)])
                    kkt = np.block([[h, aw.T], [aw, np.zeros((k, k))]])
                    try:
                        z = np.linalg.solve(kkt, np.concatenate([-f, bw]))
                    except np.linalg.LinAlgError:
                        continue
                    xx = z[:n]
                    if np.all(a_all @ xx <= hi_all + 1e-9) and np.all(a_all @ xx >= lo_all - 1e-9):
                        val = 0.5 * xx @ h @ xx + f @ xx
                        if val < best_val:
                            best, best_val = xx, val
        assert best is not None
        assert np.abs(x - best).max() < 1e-9


def test_cyclictest_histogram_percentiles() -> None:
    hist = np.zeros(100, dtype=np.int64)
    hist[10] = 50
    hist[20] = 49
    hist[90] = 1
    p = hist_pct(hist, 90.0)
    assert p == {"p50": 10.0, "p99": 20.0, "max": 90.0}


def test_cyclictest_gets_a_timeout_from_its_duration_with_slack(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The bench's cyclictest calls, through :class:`PatientSubprocess`: the timeout grows
    with ``-D`` and never drops below the bench's own; other commands are untouched."""
    seen: list[tuple[str, float | None]] = []

    def fake_run(cmd: list[str], *args: Any, **kw: Any) -> Any:
        seen.append((cmd[0], kw.get("timeout")))
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setattr(subprocess, "run", fake_run)
    patient = PatientSubprocess()
    patient.run(["/usr/bin/cyclictest", "-t1", "-D", "4", "-q"], timeout=34)
    patient.run(["/usr/bin/cyclictest", "--help"], timeout=10)
    patient.run(["/usr/bin/cyclictest", "-D", "10"], timeout=5000)
    patient.run(["lscpu"], timeout=10)
    assert seen == [("/usr/bin/cyclictest", 4 * CT_TIMEOUT_PER_S + CT_TIMEOUT_SLACK_S),
                    ("/usr/bin/cyclictest", CT_TIMEOUT_SLACK_S),
                    ("/usr/bin/cyclictest", 5000),  # the bench allowed more: kept
                    ("lscpu", 10)]
    assert patient.TimeoutExpired is subprocess.TimeoutExpired
