"""The wheel installs ``maglev_rt`` and ``hal`` only (``tools/`` stays in the repository)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

import maglev_rt

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_maglev_rt_and_hal_only(tmp_path: Path) -> None:
    """Built from the sdist, which holds the simulated plant's C source in ``firmware/host``
    (the firmware's host build compiles the same file)."""
    src = tmp_path / "src"  # a copy: building in place would leave build/ in the checkout
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "runs", "artifacts", "__pycache__", "*.so"))
    r = subprocess.run([sys.executable, "setup.py", "-q", "sdist", "-d", str(tmp_path)],
                       capture_output=True, text=True, timeout=300, cwd=src)
    assert r.returncode == 0, r.stderr
    (sdist,) = tmp_path.glob("maglev_rt-*.tar.gz")
    with tarfile.open(sdist) as t:
        in_sdist = {n.split("/", 1)[1] for n in t.getnames() if "/" in n}
    assert {"hal/_simplant.c", "firmware/host/plant.c", "firmware/host/plant.h"} <= in_sdist
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet",
                        "--wheel-dir", str(tmp_path), str(sdist)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    (wheel,) = tmp_path.glob("maglev_rt-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert top - dist_info == {"maglev_rt", "hal"}, top
    assert not any(n.startswith("tools/") for n in names)
    (info,) = dist_info
    assert f"{info}/licenses/LICENSE" in names
    entry = zipfile.ZipFile(wheel).read(f"{info}/entry_points.txt").decode()
    assert "maglev-rt = maglev_rt.cli:main" in entry
    for stem in ("maglev_rt/control/_qpkernel.", "hal/_simplant.", "maglev_rt/runtime/_wait."):
        assert any(n.startswith(stem) and n.endswith(".so") for n in names), (
            f"{stem}so was not compiled into the wheel")


@pytest.mark.requires("cc")
def test_the_install_without_a_c_compiler_names_what_to_install(tmp_path: Path) -> None:
    """A failing compiler (``CC=/bin/false``): the build stops (the extensions are required)
    and its last words say what to install, not only the compiler's own error."""
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        ".venv", ".git", "build", "*.egg-info", "runs", "artifacts", "__pycache__", "*.so"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--wheel-dir", str(tmp_path), str(src)],
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "CC": "/bin/false"})
    out = r.stdout + r.stderr
    assert r.returncode != 0, out[-2000:]
    assert "needs a C compiler and the Python headers" in out, out[-2000:]
    assert "apt-get install gcc python3-dev" in out, out[-2000:]
    assert not list(tmp_path.glob("maglev_rt-*.whl"))


def test_version_is_printed() -> None:
    r = subprocess.run([sys.executable, "-m", "maglev_rt.cli", "--version"],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0 and r.stdout.strip() == f"maglev-rt {maglev_rt.__version__}"
