"""The docs' tables that list what the code declares, generated from it.

A generated table sits in a doc between ``<!-- generated: NAME -->`` and ``<!-- end: NAME -->``;
``python -m service.doctables`` rewrites them all, and a test fails when a doc is out of date.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any

from service.metrics import FAILURE_REASONS
from worker.engine.methods import REGISTRY
from worker.engine.model.options import CONSTRAINTS, SERVER_OPTIONS, Flag, Interval, Options, Spacings

__all__ = ["DOCS", "TABLES", "render", "main"]

DOCS = Path(__file__).resolve().parents[1] / "docs"
_REGION = re.compile(r"(<!-- generated: (?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- end: (?P=name) -->)", re.S)


def _table(head: list[str], rows: list[list[str]]) -> str:
    lines = [head, ["---"] * len(head), *rows]
    return "".join("| " + " | ".join(cells) + " |\n" for cells in lines)


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def methods() -> str:
    """One row per registered method."""
    rows = [[f"`{m.name}`", m.summary, "all" if m.disturbances is None else ", ".join(sorted(m.disturbances)),
             "certified" if m.computes == "input_sequence" else "no (computes a policy)", _yes(m.given_policy),
             _yes(m.beliefs), _yes(m.splittable), _yes(m.reach_options is not None)] for m in REGISTRY.values()]
    return _table(["method", "what", "disturbances", "a given `input_sequence(s)`", "a given `policy`",
                   "belief `x0`", "batch split across workers", "reach sets"], rows)


def _number(v: float) -> str:
    """``2^20``, ``2^63 - 1`` for the large powers of two; ``1e-05`` style otherwise."""
    for k in range(16, 64):
        if v in (2**k, 2**k - 1):
            return f"2^{k}" + (" - 1" if v == 2**k - 1 else "")
    return f"{v:g}"


def _bounds(c: Any) -> str:
    if isinstance(c, Interval):
        ops = {"ge": ">=", "gt": ">", "le": "<=", "lt": "<"}
        text = ", ".join(f"{ops[k]} {_number(v)}" for k, v in c.bounds().items())
        return text + (" (integer)" if c.kind is int else "")
    if isinstance(c, Spacings):
        return "> 0, one or one per axis"
    if isinstance(c, Flag):
        return "true or false"
    return ""


def _default(value: Any) -> str:
    return "false" if value is False else "true" if value is True else f"{value:g}" if isinstance(value, float) \
        else str(value)


def options() -> str:
    """One row per request option: default, bounds, the methods that read it, meaning."""
    default = Options()
    rows = []
    for f in fields(Options):
        if f.name in SERVER_OPTIONS:
            continue
        c = CONSTRAINTS[f.name]
        users = [m.name for m in REGISTRY.values() if f.name in m.options]
        rows.append([f"`{f.name}`", _default(getattr(default, f.name)), _bounds(c),
                     "all" if len(users) == len(REGISTRY) else ", ".join(users), c.description])
    return _table(["option", "default", "bounds", "read by", "meaning"], rows)


def reach_options() -> str:
    """The options a reach set reads, per method that builds reach sets."""
    rows = [[f"`{m.name}`", ", ".join(f"`{o}`" for o in sorted(m.reach_options))]
            for m in REGISTRY.values() if m.reach_options is not None]
    return _table(["method", "options a reach set reads"], rows)


def failure_reasons() -> str:
    """The reasons of ``reachavoid_compute_failures_total``."""
    return _table(["reason", "counted when"], [[f"`{k}`", v] for k, v in FAILURE_REASONS.items()])


TABLES: dict[str, Callable[[], str]] = {"methods": methods, "options": options, "reach_options": reach_options,
                                        "failure_reasons": failure_reasons}
"""Each generated table by the name its markers carry."""


def render(text: str) -> str:
    """``text`` with every generated region filled from the code."""
    def fill(match: re.Match[str]) -> str:
        return match.group(1) + TABLES[match.group("name")]() + match.group(4)
    return _REGION.sub(fill, text)


def main() -> int:
    """Rewrite the docs' generated tables; print the files changed."""
    for path in sorted(DOCS.glob("*.md")):
        text = path.read_text()
        new = render(text)
        if new != text:
            path.write_text(new)
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
