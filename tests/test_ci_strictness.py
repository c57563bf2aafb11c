"""The skip rules of tests/conftest.py: skips on a bare machine, failures in CI."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CONFTEST = """
from tests.conftest import (REQUIREMENTS, pytest_configure, pytest_runtest_makereport,
                            pytest_runtest_setup)
REQUIREMENTS["absent-tool"] = (lambda: False, "apt-get install absent-tool")
"""
TESTS = """
import pytest

@pytest.mark.requires("absent-tool")
def test_needs_a_package():
    pass

def test_skips_for_another_reason():
    pytest.skip("the network is down")

def test_skips_for_hardware():
    pytest.skip("hardware: no DAQ card here")

def test_passes():
    pass
"""


def _run(tmp_path: Path, strict: bool) -> tuple[str, str]:
    (tmp_path / "conftest.py").write_text(CONFTEST)
    (tmp_path / "test_inner.py").write_text(TESTS)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("MAGLEV_RT_REQUIRE_ALL", None)
    if strict:
        env["MAGLEV_RT_REQUIRE_ALL"] = "1"
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "-rfEs", "test_inner.py"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=120)
    return r.stdout, r.stdout.strip().splitlines()[-1]


def test_a_missing_package_skips_with_its_install_line(tmp_path: Path) -> None:
    out, last = _run(tmp_path, strict=False)
    assert re.search(r"1 passed, 3 skipped", last), out
    assert "absent-tool is not installed (apt-get install absent-tool)" in out


def test_in_ci_only_hardware_skips_remain(tmp_path: Path) -> None:
    out, last = _run(tmp_path, strict=True)
    assert re.search(r"1 failed, 1 passed, 1 skipped, 1 error", last), out  # error: at setup
    assert "MAGLEV_RT_REQUIRE_ALL=1 and absent-tool is not installed" in out
    assert "not for absent hardware is a failure in CI: the network is down" in out
