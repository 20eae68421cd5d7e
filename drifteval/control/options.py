"""Controller options, declared once: type, default, range and a one-line doc per option.

A controller factory declares its options as a tuple of :class:`Option` in its ``options``
attribute (built-ins derive them from their gains dataclass with :func:`from_dataclass`, so the
default and the doc are the dataclass's own). The campaign spec, ``drifteval simulate
--option`` and ``drifteval controllers`` all read that declaration: a value is checked by
:meth:`Option.check` (type, finite, range), a CLI string parsed by :meth:`Option.parse`.

A factory without a declaration gets one from its signature (keyword parameters with defaults:
type from the default, no range); a factory taking ``**options`` accepts any further name.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import math
import tokenize
from dataclasses import dataclass
from typing import Any

KINDS = {"float": float, "int": int, "bool": bool, "str": str}


class OptionError(ValueError):
    """A bad controller option; ``option`` names it, the text says what is allowed."""

    def __init__(self, option: str, message: str) -> None:
        self.option = option
        super().__init__(f"{option}: {message}")


@dataclass(frozen=True)
class Option:
    """One option: ``kind`` is ``"float"``, ``"int"``, ``"bool"`` or ``"str"``; numbers lie in
    ``[low, high]`` (``low_open``/``high_open`` exclude an end); ``inf_ok`` admits +inf (a
    documented "no limit"); ``none_ok`` admits None (TOML has no null: only the default)."""

    name: str
    kind: str
    default: Any
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    inf_ok: bool = False
    none_ok: bool = False
    doc: str = ""

    def allowed(self) -> str:
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            return "a string"
        what = "an integer" if self.kind == "int" else "a number"
        lo = "-inf" if self.low is None else f"{self.low:g}"
        hi = "inf" if self.high is None else f"{self.high:g}"
        if self.low is None and self.high is None:
            return what + (" (inf allowed)" if self.inf_ok else "")
        left = "(" if self.low_open or self.low is None else "["
        right = "]" if (self.inf_ok and self.high is None) or not (
            self.high_open or self.high is None) else ")"
        return f"{what} in {left}{lo}, {hi}{right}"

    def check(self, value: Any) -> Any:
        """``value`` normalised (an int where a float is asked becomes a float), or
        :class:`OptionError` naming the option, the value and what is allowed."""
        if value is None and self.none_ok:
            return None
        bad = OptionError(self.name, f"must be {self.allowed()}, got {value!r}")
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise bad
            return value
        if self.kind == "str":
            if not isinstance(value, str):
                raise bad
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        if self.kind == "int":
            if isinstance(value, float) and not value.is_integer():
                raise bad
            value = int(value) if math.isfinite(value) else value
        if math.isnan(value) or (math.isinf(value) and not (self.inf_ok and value > 0)):
            raise bad
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            raise bad
        if self.high is not None and (value >= self.high if self.high_open else value > self.high):
            raise bad
        return float(value) if self.kind == "float" else value

    def parse(self, text: str) -> Any:
        """A command-line string as this option's type, then :meth:`check`."""
        if self.kind == "bool":
            words = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
            if text.lower() not in words:
                raise OptionError(self.name, f"must be {self.allowed()}, got {text!r}")
            return words[text.lower()]
        if self.kind == "str":
            return text
        if self.none_ok and text.lower() == "none":
            return None
        try:
            value = int(text) if self.kind == "int" else float(text)
        except ValueError:
            raise OptionError(self.name, f"must be {self.allowed()}, got {text!r}") from None
        return self.check(value)


def from_dataclass(cls: type, ranges: dict[str, dict[str, Any]]) -> tuple[Option, ...]:
    """Options of the dataclass ``cls``'s fields: default from the field, kind from its
    annotation, doc from the comment after it in the source, range from ``ranges[name]``
    (keyword arguments of :class:`Option`). Every field needs an entry (so a new field cannot
    go undeclared)."""
    docs = field_comments(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name not in ranges:
            raise AssertionError(f"{cls.__name__}.{f.name} has no declared range")
        ann = str(f.type).replace(" ", "")
        kind = ann.split("|")[0]
        if kind not in KINDS:
            raise AssertionError(f"{cls.__name__}.{f.name}: unsupported option type {f.type}")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out.append(Option(f.name, kind, default, none_ok="None" in ann, doc=docs.get(f.name, ""),
                          **ranges[f.name]))
    return tuple(out)


def from_signature(factory: Any) -> tuple[tuple[Option, ...], bool]:
    """Options of an undeclared factory: its keyword parameters with defaults (after the
    scenario), and whether it takes ``**options`` (then any other name passes)."""
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return (), True
    params = list(sig.parameters.values())
    out, var_kw = [], False
    for k, p in enumerate(params):
        if p.kind is p.VAR_KEYWORD:
            var_kw = True
            continue
        if k == 0 or p.kind is p.VAR_POSITIONAL or p.default is p.empty or p.name == "params":
            continue
        kind = next((n for n, t in (("bool", bool), ("int", int), ("float", float),
                                    ("str", str)) if type(p.default) is t), None)
        if kind is not None:
            out.append(Option(p.name, kind, p.default, inf_ok=kind == "float"))
    return tuple(out), var_kw


def check_all(options: tuple[Option, ...], values: dict[str, Any], *, open_ended: bool = False,
              where: str = "") -> dict[str, Any]:
    """``values`` checked against the declaration: an unknown name lists the allowed ones
    (unless ``open_ended``); returns the normalised values."""
    by_name = {o.name: o for o in options}
    out = {}
    for name, value in values.items():
        if name not in by_name:
            if open_ended:
                out[name] = value
                continue
            allowed = ", ".join(by_name) or "none"
            raise OptionError(name, f"unknown option{where}; allowed: {allowed}")
        out[name] = by_name[name].check(value)
    return out


def field_comments(cls: type) -> dict[str, str]:
    """Each field's doc from a class body: the trailing ``# comment`` of its
    ``name: type = default`` line, else the comment block just above it."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    trailing = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT and tok.line.strip() != tok.string.strip():
            trailing[tok.start[0]] = tok.string.lstrip("#").strip()
    out: dict[str, str] = {}
    block: list[str] = []
    for line_no, line in enumerate(source.splitlines(), 1):
        text = line.strip()
        if text.startswith("#"):
            block.append(text.lstrip("#").strip())
            continue
        head = text.split(":", 1)[0]
        if head in names and ":" in text:
            doc = trailing.get(line_no, "").strip() or " ".join(block)
            out[head] = doc
        block = []
    return out
