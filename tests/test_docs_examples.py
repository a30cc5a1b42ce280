"""Every example of README.md and docs/*.md runs as written against a live server, and prints what
the docs show.

The conventions (which blocks run, the address, shared state, ``expect-error``, ``output`` blocks
and their ``wiggle``) are written down in docs/index.md, section "Examples that run"; this test
implements exactly those.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from service.testing.servers import ROOT, LiveServer

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ADDRESS = "http://127.0.0.1:8000"
FENCE = re.compile(r"^```([A-Za-z]+)([^\n]*)\n(.*?)^```\s*$", re.M | re.S)
BUDGET_S = 120.0
RUNNABLE = ("sh", "python")
MARK = "@@docs-example-block@@"      # printed before each sh block, to cut the one process's stdout per block
NUMBER = r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?"


@dataclass(frozen=True)
class Block:
    lang: str
    flags: set[str]
    code: str
    output: str | None = None      # the ``output`` block right after it, if any
    wiggle: int = 0                # its ``wiggle=k``: units of the last shown digit a number may differ by


def blocks(path: Path) -> list[tuple[str, set[str], str]]:
    """``(language, flags, code)`` of every fenced block of ``path``, in order."""
    return [(m.group(1), set(m.group(2).split()), m.group(3)) for m in FENCE.finditer(path.read_text())]


def examples(path: Path) -> list[Block]:
    """The runnable blocks of ``path``, each with the ``output`` block that follows it (the next fenced block)."""
    found = blocks(path)
    out = []
    for i, (lang, flags, code) in enumerate(found):
        if lang == "output" and (i == 0 or found[i - 1][0] not in RUNNABLE):
            raise AssertionError(f"{path.name}: an output block must follow an sh or python block")
        if lang not in RUNNABLE:
            continue
        nxt = found[i + 1] if i + 1 < len(found) else None
        if nxt is not None and nxt[0] == "output":
            wiggle = [int(f.split("=", 1)[1]) for f in nxt[1] if f.startswith("wiggle=")]
            out.append(Block(lang, flags, code, nxt[2], wiggle[0] if wiggle else 0))
        else:
            out.append(Block(lang, flags, code))
    return out


def _squeeze(text: str) -> str:
    """Whitespace made irrelevant to the comparison: one space between two letters or digits, none elsewhere
    (so re-wrapped or re-spaced JSON still matches)."""
    return re.sub(r"\s+", lambda m: " " if (m.string[m.start() - 1:m.start()].isalnum()
                                             and m.string[m.end():m.end() + 1].isalnum()) else "", text.strip())


def _pattern(expected: str) -> tuple[re.Pattern[str], list[str]]:
    """A regex for the squeezed ``expected`` (numbers captured, ``...`` any text) and its numbers."""
    parts, numbers = [], []
    pos = 0
    for m in re.finditer(rf"(\.\.\.)|({NUMBER})", expected):
        parts.append(re.escape(expected[pos:m.start()]))
        if m.group(1):
            parts.append(".*?")
        else:
            parts.append(f"({NUMBER})")
            numbers.append(m.group(2))
        pos = m.end()
    parts.append(re.escape(expected[pos:]))
    return re.compile("".join(parts), re.S), numbers


def _unit(shown: str) -> float:
    """One unit of the last digit of ``shown``: 0.001 for 2.483, 1e-6 for 6.8e-05, 1 for 12."""
    mantissa, _, exponent = shown.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    return 10.0 ** (int(exponent or 0) - decimals)


def mismatch(printed: str, expected: str, wiggle: int = 0) -> str | None:
    """None when ``printed`` shows ``expected``: the same text, and every number equal to the shown one
    once rounded to the digits shown (give or take ``wiggle`` units of the last one); else why not."""
    pattern, shown = _pattern(_squeeze(expected))
    m = pattern.fullmatch(_squeeze(printed))
    if m is None:
        return f"printed\n{printed.strip()}\nbut the docs show\n{expected.strip()}"
    wrong = [f"printed {got} where the docs show {want} (allowed: +-{(0.5 + wiggle) * _unit(want):g})"
             for got, want in zip(m.groups(), shown, strict=True)
             if not math.isclose(float(got), float(want), abs_tol=(0.5 + wiggle) * _unit(want) * (1 + 1e-9))]
    return "\n".join([*wrong, printed.strip()]) if wrong else None


def _shell_script(sh: list[Block]) -> str:
    """One bash script: curl fails on non-2xx, except inside blocks tagged ``expect-error``; a marker
    line on stdout before each block."""
    parts = ["set -euo pipefail",
             'curl() { if [ "${EXPECT_ERROR:-0}" = 1 ]; then command curl "$@"; '
             'else command curl --fail-with-body "$@"; fi; }']
    for i, b in enumerate(sh):
        expect = "1" if "expect-error" in b.flags else "0"
        parts += [f"echo '--- block {i + 1}' >&2", f"printf '\\n{MARK}\\n'", f"EXPECT_ERROR={expect}", b.code]
    return "\n".join(parts) + "\n"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("docs-server")) as live:
        yield live


def _run(cmd: list[str], cwd: Path, name: str) -> str:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=BUDGET_S)
    assert done.returncode == 0, f"{name}: an example failed\n{done.stderr[-3000:]}\n{done.stdout[-2000:]}"
    return done.stdout


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_examples_run_against_a_live_server(server: LiveServer, path: Path, tmp_path: Path) -> None:
    found = [Block(b.lang, b.flags, b.code.replace(ADDRESS, server.url), b.output, b.wiggle)
             for b in examples(path)]
    sh = [b for b in found if b.lang == "sh"]
    py = [b for b in found if b.lang == "python"]
    if not sh and not py:
        pytest.skip(f"{path.name} has no runnable examples")
    printed: list[tuple[Block, str]] = []
    if sh:
        stdout = _run(["bash", "-c", _shell_script(sh)], tmp_path, path.name)
        printed += list(zip(sh, stdout.split(f"\n{MARK}\n")[1:], strict=True))
    printed += [(b, _run([sys.executable, "-c", b.code], tmp_path, path.name)) for b in py]
    wrong = [why for b, out in printed if b.output is not None and (why := mismatch(out, b.output, b.wiggle))]
    assert not wrong, f"{path.name}: an example prints something else than the docs show\n" + "\n\n".join(wrong)


def test_the_fence_parser_sees_tags_and_flags(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("text\n```sh expect-error\ncurl -s a\n```\n\n```json\n{}\n```\n    indented\n"
                   "```python\nprint(1)\n```\nprints\n```output wiggle=2\n1\n```\n")
    assert blocks(doc)[:2] == [("sh", {"expect-error"}, "curl -s a\n"), ("json", set(), "{}\n")]
    assert examples(doc) == [Block("sh", {"expect-error"}, "curl -s a\n"),
                             Block("python", set(), "print(1)\n", "1\n", 2)]


@pytest.mark.parametrize(("printed", "expected", "wiggle", "ok"), [
    ("ok 2.483 12\n", "ok 2.483 12", 0, True),
    ("ok 2.485 12\n", "ok 2.483 12", 0, False),           # the drift this test exists for
    ("ok 2.485 12\n", "ok 2.483 12", 2, True),            # within a declared wiggle of the last digit
    ("ok 2.4834 12", "ok 2.483 12", 0, True),             # more digits printed than shown: rounded to them
    ("ok 2.4836 12", "ok 2.483 12", 0, False),
    ("ok [-0.929, 0.471]", "ok [-0.927, 0.471]", 0, False),
    ("ok 2.483 13", "ok 2.483 12", 0, False),
    ("okay 2.483 12", "ok 2.483 12", 0, False),           # the text must match too
    ('{"id":"5f3a","lower_bound":0.43303,"x":[1,\n2]}', '{"id":"...","lower_bound":0.4330,\n "x":[1, 2]}', 0, True),
    ("6.83e-05", "6.8e-05", 0, True),
    ("7.1e-05", "6.8e-05", 0, False),
    ("0.7061", "0.706", 0, True),
    ('{"code": "x", "n": 2}', '{"code":"x","n":2}', 0, True),            # spacing is not compared
    ("ok  2.483\n12", "ok 2.483 12", 0, True),
    ("ok2.483 12", "ok 2.483 12", 0, False),
])
def test_printed_numbers_are_compared_to_the_digits_shown(printed: str, expected: str, wiggle: int, ok: bool) -> None:
    assert (mismatch(printed, expected, wiggle) is None) == ok
