"""``maglev-rt identify`` and ``export`` on a real recording of a closed-loop PRBS run of the
simulated rig (K 10 % below nominal, 0.01 V sensor noise), written by the daemon's own
telemetry process."""

from __future__ import annotations

import csv
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from maglev_rt.cli import main
from maglev_rt.config import parse_config
from maglev_rt.control.plant import PlantParams, prediction_model

K_TRUE = 1.2e-4 * 0.9

ROOT = Path(__file__).resolve().parents[1]
#: The documented experiment (docs/examples/prbs.toml), with the test's control socket.
PRBS = ((ROOT / "docs" / "examples" / "prbs.toml").read_text()
        + '\n[control]\nsocket_path = "{sock}"\n')


@pytest.fixture(scope="module")
def prbs_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("prbs")
    cfg = tmp / "prbs.toml"
    cfg.write_text(PRBS.format(sock=tmp / "ctl.sock"))
    rrd, stats = tmp / "prbs.rrd", tmp / "stats.json"
    rc = main(["run", "--clock", "virtual", "--duration", "15", "--config", str(cfg),
               "--record", str(rrd), "--stats-json", str(stats), "--quiet"])
    assert rc == 0
    return {"tmp": tmp, "rrd": rrd, "stats": json.loads(stats.read_text())}


def test_identify_recovers_k_within_2_percent_from_a_closed_loop_prbs_run(
        prbs_run: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    tmp = prbs_run["tmp"]
    out_json, snip, png = tmp / "id.json", tmp / "rig.toml", tmp / "id.png"
    capsys.readouterr()
    rc = main(["identify", str(prbs_run["rrd"]), "--json", str(out_json), "--config-snippet",
               str(snip), "--plot", str(png)])
    printed = capsys.readouterr().out
    assert rc == 0, printed
    doc = json.loads(out_json.read_text())
    assert set(doc) == {"params", "ci95", "fit_rms_v", "validation_rms_v"}
    assert set(doc["params"]) == {"K", "i0"} == set(doc["ci95"])
    k = doc["params"]["K"]
    assert abs(k / K_TRUE - 1) < 0.02, k
    assert abs(doc["params"]["i0"] / 0.514 - 1) < 0.02
    lo, hi = doc["ci95"]["K"]
    assert lo < k < hi and hi - lo < 0.05 * k
    # the noise is 0.01 V: a right model leaves about that, on the held-out part too
    assert 0.008 < doc["fit_rms_v"] < 0.012 and 0.008 < doc["validation_rms_v"] < 0.012
    assert "K N m^2/A^2" in printed and f"{k:.6g}" in printed and "Bd" in printed
    # the snippet is a valid [rig]; its derived Bd is the simulated plant's within 2 %
    cfg = parse_config(tomllib.loads(snip.read_text()), "rig.toml")
    assert cfg.rig.k_n_m2_per_a2 == k
    got = prediction_model(cfg.rig.plant_params(), 0.0, 0.005, "derived").bd
    true = prediction_model(PlantParams().scaled_k(0.9), 0.0, 0.005, "derived").bd
    np.testing.assert_allclose(got, true, rtol=0.02)
    assert "Bd = [[" in snip.read_text() and png.stat().st_size > 10_000


@pytest.mark.slow
def test_identify_keeps_the_sensor_when_a_wide_chirp_does_not_determine_it(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A +-1.2 V chirp spans over 2.5 V: y0 and gamma are tried, found undetermined (said so),
    and K, i0 are fitted alone, still within 2 %."""
    cfg = tmp_path / "chirp.toml"
    cfg.write_text(PRBS.format(sock=tmp_path / "ctl.sock").replace('"prbs"', '"chirp"')
                   .replace("amplitude_v = 0.3", "amplitude_v = 1.2")
                   .replace("band_hz = [0.5, 5.0]", "band_hz = [0.2, 1.5]")
                   .replace("duration_s = 14.0", "duration_s = 8.0")
                   .replace("[controller]", '[controller]\nmodel = "scheduled"'))
    rrd, out = tmp_path / "chirp.rrd", tmp_path / "id.json"
    assert main(["run", "--clock", "virtual", "--duration", "9", "--config", str(cfg),
                 "--record", str(rrd), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["identify", str(rrd), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "fitting K, i0, y0, gamma" in printed and "not determined by this record" in printed
    doc = json.loads(out.read_text())
    assert set(doc["params"]) == {"K", "i0"}
    assert abs(doc["params"]["K"] / K_TRUE - 1) < 0.02


def test_identify_corrupt_recording_is_one_line_and_exit_2(
        prbs_run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "cut.rrd"
    bad.write_bytes(prbs_run["rrd"].read_bytes()[:200_000])
    out = tmp_path / "id.json"
    assert main(["identify", str(bad), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(bad) in err and "Traceback" not in err
    assert not out.exists()


def test_identify_too_short_a_record_is_exit_2(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[telemetry]\ngrpc = false\n[control]\nsocket_path = "{tmp_path / "s"}"\n')
    rrd = tmp_path / "short.rrd"
    assert main(["run", "--clock", "virtual", "--duration", "0.2", "--config", str(cfg),
                 "--record", str(rrd), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["identify", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert "too short" in err and "Traceback" not in err


def test_identify_a_run_that_never_ran_is_exit_2(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The sphere on its support and safety.start = "wait": a start fault, no running
    cycle."""
    cfg = tmp_path / "c.toml"
    cfg.write_text("[hal.sim]\ninitial_y_v = 2.5\n[safety]\nstart_timeout_s = 0.1\n"
                   'start = "wait"\n'
                   f'[telemetry]\ngrpc = false\n[control]\nsocket_path = "{tmp_path / "s"}"\n')
    rrd = tmp_path / "never.rrd"
    assert main(["run", "--clock", "virtual", "--duration", "1", "--config", str(cfg),
                 "--record", str(rrd), "--quiet"]) == 4
    capsys.readouterr()
    assert main(["identify", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert "no running cycles" in err and "Traceback" not in err


def test_identify_without_scipy_names_the_extra(prbs_run: dict[str, Any],
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "scipy.optimize", None)
    assert main(["identify", str(prbs_run["rrd"])]) == 2
    assert "maglev-rt[identify]" in capsys.readouterr().err


# ------------------------------------------------------------------ export


def test_export_csv_has_one_row_per_cycle_with_units(prbs_run: dict[str, Any],
                                                     tmp_path: Path) -> None:
    out = tmp_path / "run.csv"
    assert main(["export", str(prbs_run["rrd"]), "--csv", str(out)]) == 0
    cycles = prbs_run["stats"]["cycles"]
    try:
        import pandas as pd
    except ImportError:
        with out.open() as f:
            rows = list(csv.DictReader(f))
        names = list(rows[0])
        assert len(rows) == cycles
        assert [int(r["cycle"]) for r in rows] == list(range(cycles))
        assert all(-3 <= float(r["u_v"]) <= 5 for r in rows)
        ev = [r["event_text"] for r in rows if r["event_text"]]
        assert any("starting -> running" in e for e in ev)
        assert any("end of run" in e for e in ev)
    else:
        df = pd.read_csv(out)
        names = list(df.columns)
        assert len(df) == cycles and (df["cycle"].to_numpy() == np.arange(cycles)).all()
        assert df["u_v"].between(-3, 5).all()
        ev = df["event_text"].dropna()
        assert ev.str.contains("starting -> running").any()
        assert ev.str.contains("end of run").any()
    for col in ("t_s", "y_v", "r_v", "ydot_v_per_s", "u_v", "u_cmd_v", "qp_us", "lateness_us",
                "read_us", "write_us", "state_code", "qp_path_code", "u_min_v", "u_max_v",
                "qp_misses_count", "event_text"):
        assert col in names, col


def test_export_parquet_reads_back(prbs_run: dict[str, Any], tmp_path: Path) -> None:
    import pyarrow.parquet as pq  # rerun-sdk depends on pyarrow: always here

    out = tmp_path / "run.parquet"
    assert main(["export", str(prbs_run["rrd"]), "--parquet", str(out)]) == 0
    t = pq.read_table(out)
    assert t.num_rows == prbs_run["stats"]["cycles"] and "y_v" in t.column_names


def test_export_without_pyarrow_names_the_extra(prbs_run: dict[str, Any], tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    out = tmp_path / "run.parquet"
    assert main(["export", str(prbs_run["rrd"]), "--parquet", str(out)]) == 2
    assert "maglev-rt[parquet]" in capsys.readouterr().err and not out.exists()


@pytest.mark.parametrize("content", [b"", b"garbage", b"RRF2"])
def test_export_corrupt_recording_is_one_line_and_exit_2(
        tmp_path: Path, content: bytes, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(content)
    out = tmp_path / "out.csv"
    assert main(["export", str(bad), "--csv", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(bad) in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob(".*partial*"))


def test_export_truncated_recording_is_exit_2(prbs_run: dict[str, Any], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "cut.rrd"
    bad.write_bytes(prbs_run["rrd"].read_bytes()[:300_000])
    assert main(["export", str(bad), "--csv", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "truncated" in err, err


def test_tune_reads_the_recorded_config_through_the_same_reader(
        prbs_run: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    """``tune --config RUN.rrd`` re-runs the recorded configuration (the PRBS, K 10 % low)."""
    assert main(["tune", "--config", str(prbs_run["rrd"]), "--duration", "2", "--no-plot",
                 "--jobs", "1"]) == 0
    out = capsys.readouterr().out
    assert "current config" in out and "2 s simulated" in out


def test_tune_on_a_corrupt_recording_is_exit_2(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "x.rrd"
    bad.write_bytes(b"junk")
    assert main(["tune", "--config", str(bad), "--no-plot"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err
