"""Every example of README.md and docs/*.md runs as written against a live server.

The conventions (which blocks run, the address, shared state, ``expect-error``) are written down in
docs/index.md, section "Examples that run"; this test implements exactly those.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.service_support import ROOT, LiveServer

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
ADDRESS = "http://127.0.0.1:8000"
FENCE = re.compile(r"^```([A-Za-z]+)([^\n]*)\n(.*?)^```\s*$", re.M | re.S)
BUDGET_S = 120.0


def blocks(path: Path) -> list[tuple[str, set[str], str]]:
    """``(language, flags, code)`` of every fenced block of ``path``, in order."""
    return [(m.group(1), set(m.group(2).split()), m.group(3)) for m in FENCE.finditer(path.read_text())]


def _shell_script(sh: list[tuple[set[str], str]]) -> str:
    """One bash script: curl fails on non-2xx, except inside blocks tagged ``expect-error``."""
    parts = ["set -euo pipefail",
             'curl() { if [ "${EXPECT_ERROR:-0}" = 1 ]; then command curl "$@"; '
             'else command curl --fail-with-body "$@"; fi; }']
    for i, (flags, code) in enumerate(sh):
        expect = "1" if "expect-error" in flags else "0"
        parts += [f"echo '--- block {i + 1}' >&2", f"EXPECT_ERROR={expect}", code]
    return "\n".join(parts) + "\n"


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    with LiveServer(tmp_path_factory.mktemp("docs-server")) as live:
        yield live


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_examples_run_against_a_live_server(server: LiveServer, path: Path, tmp_path: Path) -> None:
    found = blocks(path)
    sh = [(flags, code.replace(ADDRESS, server.url)) for lang, flags, code in found if lang == "sh"]
    py = [code.replace(ADDRESS, server.url) for lang, _, code in found if lang == "python"]
    if not sh and not py:
        pytest.skip(f"{path.name} has no runnable examples")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs = [["bash", "-c", _shell_script(sh)]] if sh else []
    runs += [[sys.executable, "-c", code] for code in py]
    for cmd in runs:
        done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=BUDGET_S)
        assert done.returncode == 0, f"{path.name}: an example failed\n{done.stderr[-3000:]}\n{done.stdout[-2000:]}"


def test_the_fence_parser_sees_tags_and_flags(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("text\n```sh expect-error\ncurl -s a\n```\n\n```json\n{}\n```\n    indented\n")
    assert blocks(doc) == [("sh", {"expect-error"}, "curl -s a\n"), ("json", set(), "{}\n")]
