"""Installing and running as a service: the systemd unit, and what `make run` installs."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "docs" / "maglev-rt.service"


def _settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        m = re.match(r"^([A-Za-z]+)=(.*)$", line.strip())
        if m:
            out.setdefault(m[1], []).append(m[2])
    return out


def test_unit_has_what_a_rig_needs() -> None:
    s = _settings(UNIT.read_text())
    assert s["User"] == ["maglev"] and "dialout" in s["SupplementaryGroups"][0]
    assert s["AmbientCapabilities"] == ["CAP_SYS_NICE CAP_IPC_LOCK"]
    assert s["LimitMEMLOCK"] == ["infinity"] and s["RuntimeDirectory"] == ["maglev-rt"]
    assert s["Restart"] == ["no"] and s["KillSignal"] == ["SIGTERM"]
    assert "maglev-rt run --config" in s["ExecStart"][0]
    # the reason for Restart=no is written next to it
    assert "unattended" in UNIT.read_text()


@pytest.mark.requires("systemd-analyze")
def test_unit_passes_systemd_analyze_verify(tmp_path: Path) -> None:
    """``systemd-analyze verify`` on the unit, its ExecStart pointed at this checkout's
    ``maglev-rt`` (verify checks that the program exists); any complaint fails."""
    exe = Path(sys.executable).with_name("maglev-rt")
    assert exe.exists(), exe
    unit = tmp_path / "maglev-rt.service"
    unit.write_text(UNIT.read_text().replace("/opt/maglev-rt/.venv/bin/maglev-rt", str(exe)))
    r = subprocess.run([shutil.which("systemd-analyze") or "systemd-analyze", "verify",
                        str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [ln for ln in (r.stdout + r.stderr).splitlines() if str(unit) in ln]
    assert r.returncode == 0 and not complaints, r.stdout + r.stderr


def test_make_run_installs_only_what_the_daemon_needs(tmp_path: Path) -> None:
    """``make run`` on a fresh clone: ``pip install -e .`` (no extras); the development
    extras (playwright, cvxpy, ...) come with ``make test``. Checked on the Makefile's
    plan (``make -n`` in a copy without .venv) and on the dependency lists."""
    if shutil.which("make") is None:
        pytest.skip("make is not installed (apt-get install make)")
    shutil.copy(ROOT / "Makefile", tmp_path / "Makefile")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    # the stamps' prerequisites
    makefile = (ROOT / "Makefile").read_text().replace("\\\n", " ")  # joined continuations
    kernel = re.search(r"^KERNEL := (.+)$", makefile, re.M)
    assert kernel, "the Makefile names no KERNEL prerequisites"
    for src in kernel[1].split():
        (tmp_path / src).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / src, tmp_path / src)
    run = subprocess.run(["make", "-n", "run"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=30).stdout
    pips = [ln for ln in run.splitlines() if "pip install" in ln and "--upgrade pip" not in ln]
    assert pips and all(re.search(r"install --quiet -e \.$", ln) for ln in pips), run
    test = subprocess.run(["make", "-n", "test"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=30).stdout
    assert "-e '.[dev]'" in test
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    names = {re.split(r"[<>=\[ ]", d, maxsplit=1)[0].lower() for d in deps}
    assert not names & {"playwright", "cvxpy", "matplotlib", "pytest", "osqp", "scipy"}, names
