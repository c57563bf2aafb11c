"""Offline tools: paper reproduction, benchmarks, recording plots."""

from collections.abc import Iterable


def md_table(head: list[str], rows: Iterable[Iterable[object]]) -> list[str]:
    """A markdown table's lines: the header, its rule, one line per row of cells."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head),
            *("| " + " | ".join(map(str, row)) + " |" for row in rows)]
