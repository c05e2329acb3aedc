"""A knob: one config field's metadata (help, unit, range, panel label), the one source of its CLI
option, its panel control and its range check.

    K: int = knob(3, "short-term anchors", lo=1, hi=16, panel="K anchors")

``knob`` returns a dataclasses.field whose metadata holds a ``Knob``; ``knobs_of(Config)`` reads them
back in field order. Torch-free: the CLI builds its options from here before any model loads.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError


@dataclass(frozen=True)
class Knob:
    name: str
    kind: type  # int | float | bool | str (the value's type; None also allowed when ``optional``)
    default: Any
    help: str
    concern: str  # sampling | scoring | refine | run: which stage of the planner reads it
    unit: str = ""  # e.g. "s" (shown in the help and the panel label)
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False  # the range excludes lo: (lo, hi]
    choices: tuple[str, ...] = ()
    optional: bool = False  # None is a valid value (its meaning is in the help)
    note: str = ""  # appended to the range in error messages, e.g. "(0 = off)"
    panel: str = ""  # the panel control's label; "" = not on the panel
    step: float | None = None  # the panel slider's step

    @property
    def range(self) -> str:
        """The valid values as error messages and --help print them: 1..16, (0, 1], pivot | direct."""
        if self.choices:
            return " | ".join(self.choices)
        if self.kind is bool:
            return "true | false"
        if self.lo is None and self.hi is None:
            return f"any {self.kind.__name__}"
        unit = f" {self.unit}" if self.unit else ""
        if self.hi is None:
            return f">= {self.lo:g}{unit}"
        if self.lo_open:
            return f"({self.lo:g}, {self.hi:g}]{unit}"
        return f"{self.lo:g}..{self.hi:g}{unit}"

    def valid(self, value: Any) -> bool:
        if value is None:
            return self.optional
        if self.choices:
            return value in self.choices
        if self.kind is bool:
            return value in (True, False)  # bool, or an int / numpy bool 0 / 1
        if self.kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            return False
        if self.kind is str:
            return isinstance(value, str)
        if isinstance(value, str):
            return False  # a number given as text (parse it first)
        try:
            v = float(value)
        except (TypeError, ValueError):
            return False
        if self.lo is not None and (v < self.lo or (self.lo_open and v == self.lo)):
            return False
        return self.hi is None or v <= self.hi

    def check(self, value: Any) -> None:
        """Raise ConfigError naming the knob unless value is valid."""
        if not self.valid(value):
            note = f" {self.note}" if self.note else ""
            raise ConfigError(f"{self.name}: {value!r} is outside its valid range {self.range}{note}")


def knob(default: Any, help: str, *, kind: type | None = None, concern: str, **meta) -> dataclasses.Field:
    """A dataclass field carrying its Knob (kind: the default's type unless given)."""
    kind = kind or type(default)
    return dataclasses.field(
        default=default, metadata={"knob": dict(kind=kind, help=help, concern=concern, default=default, **meta)}
    )


def knobs_of(cls) -> dict[str, Knob]:
    """The Knobs of a dataclass's knob fields, by name, in field order."""
    return {f.name: Knob(name=f.name, **f.metadata["knob"]) for f in dataclasses.fields(cls) if "knob" in f.metadata}
