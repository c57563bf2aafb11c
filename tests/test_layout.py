"""Project layout rules that a reviewer would otherwise have to remember."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAX_LINES = 450


def test_a_long_module_says_why_it_is_one_piece() -> None:
    long = []
    for path in sorted([*ROOT.glob("maglev_rt/**/*.py"), *ROOT.glob("hal/**/*.py")]):
        text = path.read_text()
        if text.count("\n") > MAX_LINES:
            doc = ast.get_docstring(ast.parse(text)) or ""
            if "one piece" not in doc.lower():
                long.append(f"{path.relative_to(ROOT)} ({text.count(chr(10))} lines)")
    assert not long, (f"over {MAX_LINES} lines without a sentence saying why it is one piece: "
                      + ", ".join(long))


def test_every_wing_says_what_it_may_import() -> None:
    for wing in ("control", "runtime", "config", "services"):
        doc = ast.get_docstring(ast.parse((ROOT / "maglev_rt" / wing / "__init__.py").read_text()))
        assert doc and "import" in doc, wing
