"""README.md pastes: every shell block runs as written from the repository's root.

Blocks are fenced ```` ```sh ````; the words after ``sh`` are the marker convention the
README documents ("Other commands"): ``skip=REASON`` (``long``, ``rig``, ``qemu``) is not
run here, ``needs=port-N`` runs only while that TCP port is free on loopback. Each block
runs under ``bash -e -o pipefail`` in a scratch directory holding links to the
repository's files and its ``.venv`` (this interpreter's environment), so that what the
commands write (``runs/``, plots) stays out of the working tree; ``XDG_RUNTIME_DIR`` is
the scratch directory too (the control socket's default lives there). A real-time run
that stops on a timing fault (stale data, deadlines: a loaded machine) is run once more.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^ *```(?P<info>[^\n`]*)\n(?P<body>.*?)^ *```\s*$", re.M | re.S)
SKIPS = {"long", "rig", "qemu"}


def blocks() -> list[tuple[int, str, str]]:
    """``(line, info, body)`` of every fenced block of README.md."""
    text = (ROOT / "README.md").read_text()
    return [(text.count("\n", 0, m.start()) + 1, m["info"].strip(), m["body"])
            for m in FENCE.finditer(text)]


def test_every_block_is_marked() -> None:
    """Every block is a shell block, and its marker is one the README documents."""
    for line, info, _ in blocks():
        words = info.split()
        assert words and words[0] == "sh", f"README.md:{line}: block without `sh` ({info!r})"
        for w in words[1:]:
            k, _, v = w.partition("=")
            assert (k == "skip" and v in SKIPS) or (k == "needs" and v.startswith("port-")), \
                f"README.md:{line}: unknown marker {w!r}"


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _scratch(tmp: Path) -> Path:
    """A directory that looks like the repository after ``make install``."""
    d = tmp / "repo"
    d.mkdir()
    for p in ROOT.iterdir():
        if p.name in (".venv", ".git", "runs", "artifacts") or p.name.startswith("."):
            continue
        (d / p.name).symlink_to(p)
    (d / ".venv").symlink_to(Path(sys.prefix))
    return d


RUNNABLE = [b for b in blocks() if not any(w.startswith("skip=") for w in b[1].split()[1:])]


@pytest.mark.parametrize("line,info,body", RUNNABLE, ids=[f"line{b[0]}" for b in RUNNABLE])
def test_readme_block_runs(line: int, info: str, body: str, tmp_path: Path) -> None:
    for w in info.split()[1:]:
        if w.startswith("needs=port-") and not _port_free(int(w.removeprefix("needs=port-"))):
            pytest.skip(f"README.md:{line} needs port {w.removeprefix('needs=port-')}, busy")
    d = _scratch(tmp_path)
    (tmp_path / "xdg").mkdir(mode=0o700)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "XDG_RUNTIME_DIR": str(tmp_path / "xdg"),
           "TMPDIR": str(tmp_path)}
    def run() -> subprocess.CompletedProcess[str]:
        return subprocess.run(["bash", "-e", "-o", "pipefail", "-c", body], cwd=d, env=env,
                              capture_output=True, text=True, timeout=600)

    r = run()
    if r.returncode == 4 and re.search(r"fault: (stale data|deadline)", r.stderr):
        r = run()  # a real-time HIL run that faulted on timing: the machine's load, once
    assert r.returncode == 0, (f"README.md:{line}: exit {r.returncode}\n--- stdout\n"
                               f"{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}")
