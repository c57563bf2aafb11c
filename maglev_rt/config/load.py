"""The daemon's configuration: TOML -> frozen typed dataclasses, every problem at once.

The driver of the package (schema <- rules <- this module, no cycles): loading, parsing
(a generic walk of :mod:`maglev_rt.config.schema`, strict types: a boolean is not an
integer, a quoted number not a number, an integer is a float), unknown keys with their near
misses or the section they belong to (as mopidy's config does), the problems' exception,
writing TOML and :func:`with_overrides`; the rules relating several keys are in
:mod:`maglev_rt.config.rules`. README, "Configuration", says what is checked.

One piece (over 450 lines): parsing walks the schema generically and writing TOML walks
it back; the two are mirror images and share their helpers.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import textwrap
import tomllib
import typing
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from maglev_rt.config.rules import _cross_checks
from maglev_rt.config.schema import (
    Config,
    ConfigProblem,
    KeySpec,
    _problem,
    _show,
    _spec,
    config_to_dict,
)

_BAD: Any = object()  # a value that failed its checks (a problem was recorded)

#: Keys that were removed, and why: a file that still has one loads, with a
#: :class:`ConfigWarning` naming it, and the key is ignored.
REMOVED_KEYS = {
    "controller.qp_kernel": "the compiled walk always runs",
    "hal.sim.kernel": "the compiled plant always runs",
}


class ConfigWarning(UserWarning):
    """A configuration that loads but asks for an edit (a removed key)."""


_WARNED: dict[Any, Any] = {}  # the warnings' registry: each one once per process


def _warn_removed(data: dict[str, Any], source: str) -> None:
    """One :class:`ConfigWarning` per removed key in ``data``, named at ``source``."""
    for dotted, why in REMOVED_KEYS.items():
        node: Any = data
        for name in dotted.split("."):
            node = node.get(name, _BAD) if isinstance(node, dict) else _BAD
        if node is not _BAD:
            warnings.warn_explicit(f"{dotted} is gone: {why}; remove the key", ConfigWarning,
                                   source, 0, registry=_WARNED)


# --------------------------------------------------------------------------- problems


class ConfigError(Exception):
    """The configuration could not be loaded; :attr:`problems` lists every reason.

    ``str()`` gives one line per problem, each starting with the source (file name).
    """

    def __init__(self, problems: list[ConfigProblem], source: str) -> None:
        self.problems = problems
        self.source = source
        super().__init__("\n".join(p.describe(source) for p in problems))


# --------------------------------------------------------------------------- parsing

@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _is_schema(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _item_type(tp: Any) -> Any:
    """``X`` for ``tuple[X, ...]``, else ``None``."""
    if typing.get_origin(tp) is tuple:
        return typing.get_args(tp)[0]
    return None


_TYPE_NOUN = {bool: "a boolean (true or false)", int: "an integer", float: "a number",
              str: "a string"}
_TYPE_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def _bool_or_choice(tp: Any) -> bool:
    """``bool | str``: a boolean, or one of the key's string ``choices`` (e.g. "auto")."""
    return set(typing.get_args(tp)) == {bool, str}


def _noun(tp: Any) -> str:
    if _bool_or_choice(tp):
        return "true, false or a string"
    item = _item_type(tp)
    if item is not None:
        return "an array of tables" if _is_schema(item) else f"an array of {_TYPE_PLURAL[item]}"
    return "a table" if _is_schema(tp) else _TYPE_NOUN[tp]


def _got(raw: Any) -> str:
    if isinstance(raw, bool):
        return "a boolean"
    for t, noun in ((int, "an integer"), (float, "a float"), (str, "a string"),
                    (list, "an array"), (tuple, "an array"), (dict, "a table")):
        if isinstance(raw, t):
            return noun
    return "a date/time" if hasattr(raw, "isoformat") else type(raw).__name__


def _type_problem(tp: Any, raw: Any, path: str) -> ConfigProblem:
    expected = _noun(tp)
    hint = ""
    if isinstance(raw, str) and tp in (int, float):
        try:
            float(raw)
            hint = " (remove the quotes)"
        except ValueError:
            pass
    elif isinstance(raw, float) and tp is int and raw.is_integer():
        hint = f" (write {int(raw)})"
    elif isinstance(raw, str) and tp is bool and raw.lower() in ("true", "false"):
        hint = f" (write {raw.lower()} without quotes)"
    return _problem(path, raw, expected, f"expected {expected}, got {_got(raw)}{hint}")


def _close(word: str, candidates: list[str]) -> list[str]:
    """Near misses of ``word``: whole-name matches, else matches of a name's words.

    ``horizn`` is far from ``prediction_horizon`` as a whole but close to its last word, so
    both ``prediction_horizon`` and ``control_horizon`` are suggested.
    """
    lower = {c.lower(): c for c in candidates}
    hits = difflib.get_close_matches(word.lower(), list(lower), n=3, cutoff=0.6)
    if hits:
        return [lower[h] for h in hits]
    scored = []
    for c in candidates:
        words = c.lower().split("_")
        parts = ["_".join(words[i:j]) for i in range(len(words))
                 for j in range(i + 1, len(words) + 1)]
        parts = [p for p in parts if len(p) >= 3] or [c.lower()]
        score = max(difflib.SequenceMatcher(None, word.lower(), p).ratio() for p in parts)
        if score >= 0.8:
            scored.append((-score, c))
    return [c for _, c in sorted(scored)[:3]]


def _or_list(names: list[str], quote: str = "`") -> str:
    q = [f"{quote}{n}{quote}" for n in names]
    return q[0] if len(q) == 1 else ", ".join(q[:-1]) + " or " + q[-1]


def _paths(cls: type, prefix: str = "") -> Iterator[str]:
    """Every key and table path of the schema table ``cls``, depth first."""
    for f in dataclasses.fields(cls):
        tp = _hints(cls)[f.name]
        yield f"{prefix}{f.name}"
        if _is_schema(tp):
            yield from _paths(tp, f"{prefix}{f.name}.")


def _unknown(name: str, raw: Any, path: str, cls: type, prefix: str) -> ConfigProblem:
    known = [f.name for f in dataclasses.fields(cls)]
    where = f"[{prefix}]" if prefix else "the top level"
    near = _close(name, known)
    elsewhere = [] if near else [p for p in _paths(Config) if p.rsplit(".", 1)[-1] == name]
    why = (f"did you mean {_or_list(near)}?" if near
           else f"it belongs elsewhere: {_or_list(elsewhere)}" if elsewhere
           else f"the keys of {where} are {', '.join(known)}")
    return _problem(path, raw, f"a key of {where}", f"unknown key `{path}`; {why}")


def _parse_table(cls: type, raw: Any, prefix: str, out: list[ConfigProblem]) -> Any:
    """Build ``cls`` from the TOML table ``raw``; problems go to ``out``, bad keys default."""
    if not isinstance(raw, dict):
        out.append(_problem(prefix, raw, "a table", f"expected a table, got {_got(raw)}"))
        return cls()
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        path = f"{prefix}.{name}" if prefix else name
        if path in REMOVED_KEYS:
            continue  # named by _warn_removed
        if name not in fields:
            out.append(_unknown(name, value, path, cls, prefix))
            continue
        parsed = _parse_value(hints[name], value, path, _spec(fields[name]), out)
        if parsed is not _BAD:
            kwargs[name] = parsed
    for name, f in fields.items():
        if _spec(f).required and name not in raw:
            path = f"{prefix}.{name}"
            doc = _spec(f).doc.rstrip(".")
            out.append(_problem(path, None, _noun(hints[name]), f"missing key ({doc})"))
    return cls(**kwargs)


def _parse_value(tp: Any, raw: Any, path: str, spec: KeySpec, out: list[ConfigProblem]) -> Any:
    if _is_schema(tp):
        return _parse_table(tp, raw, path, out)
    item = _item_type(tp)
    if item is not None:
        if not isinstance(raw, (list, tuple)):
            out.append(_type_problem(tp, raw, path))
            return _BAD
        n_before = len(out)
        if _is_schema(item):
            items = [_parse_table(item, r, f"{path}[{i}]", out) for i, r in enumerate(raw)]
        else:
            items = [_parse_scalar(item, r, f"{path}[{i}]", spec, out) for i, r in enumerate(raw)]
        if len(out) > n_before:
            return _BAD
        value: Any = tuple(items)
    else:
        value = _parse_scalar(tp, raw, path, spec, out)
        if value is _BAD:
            return _BAD
    if spec.check is not None:
        expected = spec.check(value)
        if expected is not None:
            out.append(_problem(path, raw, expected))
            return _BAD
    return value


def _in_bounds(v: float, s: KeySpec) -> bool:
    return not ((s.ge is not None and v < s.ge) or (s.gt is not None and v <= s.gt)
                or (s.le is not None and v > s.le) or (s.lt is not None and v >= s.lt))


def _parse_scalar(tp: Any, raw: Any, path: str, spec: KeySpec, out: list[ConfigProblem]) -> Any:
    if _bool_or_choice(tp):
        if isinstance(raw, bool):
            return raw
        listed = "true, false or " + ", ".join(f'"{c}"' for c in spec.choices)
        if not isinstance(raw, str):
            out.append(_problem(path, raw, listed, f"expected {listed}, got {_got(raw)}"))
            return _BAD
        if raw not in spec.choices:
            hint = " (write true or false without quotes)" if raw.lower() in ("true", "false") \
                else ""
            out.append(_problem(path, raw, listed, f"must be {listed}{hint}"))
            return _BAD
        return raw
    number = isinstance(raw, (int, float)) and not isinstance(raw, bool)
    ok = {bool: isinstance(raw, bool), int: isinstance(raw, int) and not isinstance(raw, bool),
          float: number, str: isinstance(raw, str)}[tp]
    if not ok:
        out.append(_type_problem(tp, raw, path))
        return _BAD
    value = float(raw) if tp is float else raw
    if tp is float and not math.isfinite(value):
        out.append(_problem(path, raw, "a finite number"))
        return _BAD
    if spec.choices and value not in spec.choices:
        listed = ", ".join(f'"{c}"' for c in spec.choices)
        near = _close(str(value), list(spec.choices))
        hint = f"; did you mean {_or_list(near, quote=chr(34))}?" if near else ""
        out.append(_problem(path, raw, f"one of {listed}", f"must be one of {listed}{hint}"))
        return _BAD
    if tp in (int, float) and not _in_bounds(value, spec):
        why = f" ({spec.why})" if spec.why else ""
        out.append(_problem(path, raw, spec.bounds_text(), f"must be {spec.bounds_text()}{why}"))
        return _BAD
    return value


# --------------------------------------------------------------------------- public API


def parse_config(data: dict[str, Any], source: str = "<config>") -> Config:
    """Validate a parsed TOML document and build the :class:`Config`.

    Parameters
    ----------
    data : the document as ``tomllib`` returns it (an empty dict gives the defaults).
    source : name used in the messages (the file name).

    Raises
    ------
    ConfigError
        With every problem found, when there is at least one.
    """
    problems: list[ConfigProblem] = []
    _warn_removed(data, source)
    cfg = _parse_table(Config, data, "", problems)
    _cross_checks(cfg, problems)
    if problems:
        raise ConfigError(problems, source)
    return typing.cast(Config, cfg)


def load_config(path: str | Path | None = None,
                overrides: dict[str, Any] | None = None) -> Config:
    """Read and validate a TOML file; ``None`` gives the defaults.

    ``overrides`` (dotted keys, e.g. from ``--device``) replace the file's values before the
    one validation, so a rule relating an overridden key to the file's keys sees the
    result (``loop.clock_source = "rig"`` in the file with ``--device serial://...``).

    Raises
    ------
    ConfigError
        If the file cannot be read, is not valid TOML (line and column in the message), or
        fails validation.
    """
    if path is None:
        return Config() if not overrides else parse_config(_apply(overrides, {}), "<defaults>")
    source = str(path)
    try:
        text = Path(path).read_bytes().decode("utf-8")
        text = text.removeprefix("\ufeff")  # a UTF-8 byte-order mark (Windows editors)
    except OSError as e:
        raise ConfigError([_problem("", source, "a readable file",
                                    f"cannot read the file: {e.strerror or e}")], source) from e
    except UnicodeDecodeError as e:
        raise ConfigError([_problem("", source, "UTF-8 text",
                                    f"not UTF-8 text (byte {e.start})")], source) from e
    except ValueError as e:  # a NUL byte in the path
        raise ConfigError([_problem("", source, "a path without NUL bytes",
                                    "the file name contains a NUL byte")], source) from e
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = re.search(r"\(at line (\d+), column (\d+)\)$", msg)
        if m:
            msg = f"line {m[1]}, column {m[2]}: invalid TOML: {msg[:m.start()].strip()}"
        else:
            msg = f"invalid TOML: {msg}"
        raise ConfigError([_problem("", None, "valid TOML", msg)], source) from e
    return parse_config(_apply(overrides or {}, data), source)


def _apply(changes: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """``data`` (a parsed TOML document) with dotted keys set, tables created as needed; a
    key under something that is not a table is left for the validator to report."""
    for dotted, value in changes.items():
        *parents, leaf = dotted.split(".")
        node = data
        for p in parents:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                break
            node = nxt
        else:
            node[leaf] = value
    return data


def config_to_toml(cfg: Config, comments: bool = False) -> str:
    """The configuration as TOML that :func:`load_config` reads back to an equal object.

    With ``comments`` every section and key is preceded by its documentation (this is how
    the shipped ``config.toml`` was written).
    """
    lines: list[str] = []
    _emit(cfg, "", lines, comments, None)
    return "\n".join(lines).strip("\n") + "\n"


def format_effective(cfg: Config, source: str | None = None) -> str:
    """The effective configuration for ``check-config``: TOML, every key, non-defaults marked.

    A key whose value differs from the default ends in ``# default: <value>``. The output
    parses back (:func:`parse_config`) to an equal :class:`Config`.
    """
    head = [f"# Effective configuration{f' from {source}' if source else ''}; keys not set"
            " there have their defaults.", "# A changed value is marked `# default: ...`.", ""]
    lines: list[str] = []
    _emit(cfg, "", lines, False, Config())
    return "\n".join(head + lines).strip("\n") + "\n"


# --------------------------------------------------------------------------- TOML writing


def _literal(v: Any) -> str:
    return _show(v, None)  # repr of a float round-trips, and TOML reads inf/nan/1e-05 alike


def _doc_lines(spec: KeySpec, tp: Any) -> list[str]:
    text = spec.doc
    if spec.choices:
        text += " One of: " + " | ".join((["true", "false"] if _bool_or_choice(tp) else [])
                                         + [f'"{c}"' for c in spec.choices]) + "."
    bounds = spec.bounds_text().replace(" ", "\0")  # keep "<= 1" on one line
    if bounds:
        text += f" {'Each entry must' if _item_type(tp) else 'Must'} be {bounds}."
    return ["# " + line.replace("\0", " ") for line in textwrap.wrap(text, 96)]


def _emit(obj: Any, path: str, lines: list[str], comments: bool, default: Any) -> None:
    """Write ``obj`` (a table) at ``path``: its scalars, then arrays of tables, then tables."""
    cls: type = type(obj)
    hints = _hints(cls)
    fs = dataclasses.fields(cls)
    tables = [f for f in fs if _is_schema(hints[f.name])]
    arrays = [f for f in fs if _is_schema(_item_type(hints[f.name]))
              and getattr(obj, f.name)]
    scalars = [f for f in fs if f not in tables and f not in arrays]

    def doc(f: dataclasses.Field[Any]) -> list[str]:
        return _doc_lines(_spec(f), hints[f.name]) if comments else []
    for f in scalars:
        v = getattr(obj, f.name)
        lines.extend(doc(f))
        mark = ""
        if default is not None and v != getattr(default, f.name):
            mark = f"  # default: {_literal(getattr(default, f.name))}"
        lines.append(f"{f.name} = {_literal(v)}{mark}")
    for f in arrays:
        items = getattr(obj, f.name)
        lines.extend(["", *doc(f)])
        if default is not None and items != getattr(default, f.name):
            lines.append("# changed from the default profile")
        for i, item in enumerate(items):
            lines.extend([""] if i else [])
            lines.append(f"[[{path}.{f.name}]]")
            _emit(item, "", lines, comments and i == 0, None)
    for f in tables:
        sub = f"{path}.{f.name}" if path else f.name
        lines.extend(["", *doc(f), f"[{sub}]"])
        _emit(getattr(obj, f.name), sub, lines, comments,
              None if default is None else getattr(default, f.name))


def with_overrides(cfg: Config, changes: dict[str, Any], source: str = "<overrides>") -> Config:
    """A copy of ``cfg`` with dotted keys changed, validated like a file.

    ``with_overrides(cfg, {"controller.prediction_horizon": 10})``; array values (the
    reference profile) are given as lists of dicts. Raises :class:`ConfigError`.
    """
    known = set(_paths(Config))
    for dotted, value in changes.items():
        if dotted not in known:
            raise ConfigError([_problem(dotted, value, "an existing key",
                                        f"unknown key `{dotted}`")], source)
    return parse_config(_apply(changes, config_to_dict(cfg)), source)
