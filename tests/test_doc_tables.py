"""The docs' generated tables (methods, options, ...) match the code they are generated from."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

from service import doctables
from service.metrics import FAILURE_REASONS

ROOT = Path(__file__).resolve().parents[1]

DOCS = sorted(doctables.DOCS.glob("*.md"))


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_generated_tables_are_up_to_date(path) -> None:  # type: ignore[no-untyped-def]
    text = path.read_text()
    assert doctables.render(text) == text, f"run python -m service.doctables ({path.name} is out of date)"


def test_every_table_is_in_some_doc() -> None:
    text = "".join(p.read_text() for p in DOCS)
    for name in doctables.TABLES:
        assert f"<!-- generated: {name} -->" in text, name


def test_the_generator_notices_a_stale_table() -> None:
    stale = "<!-- generated: methods -->\n| nothing |\n<!-- end: methods -->"
    assert doctables.render(stale) != stale and "`dp`" in doctables.render(stale)


def _codes() -> set[tuple[int, str]]:
    """Every (status, code) the service answers with: the first two arguments of each ``ApiError(...)``,
    ``error_response(...)`` or ``_refuse(...)`` call in service/."""
    found = set()
    for path in (ROOT / "service").rglob("*.py"):
        if "testing" in path.parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and len(node.args) >= 2:
                status, code = node.args[0], node.args[1]
                if isinstance(status, ast.Constant) and isinstance(status.value, int) and \
                        isinstance(code, ast.Constant) and isinstance(code.value, str):
                    found.add((status.value, code.value))
    return found


def test_the_error_table_lists_every_code_the_service_answers_with() -> None:
    table = (ROOT / "docs" / "api.md").read_text().split("## Errors", 1)[1]
    rows = {(int(m.group(1)), code) for m in re.finditer(r"^\| (\d{3}) \| ([^|]+) \|", table, re.M)
            for code in re.findall(r"`([a-z_]+)`", m.group(2))}
    codes = _codes()
    assert len(codes) > 15 and {(431, "headers_too_large"), (503, "queue_wait")} <= codes
    assert codes - rows == set()


def test_every_failure_reason_counted_is_declared() -> None:
    counted = set()
    for path in (ROOT / "service").rglob("*.py"):
        counted |= set(re.findall(r"failures\.labels\(\"([a-z_]+)\"\)", path.read_text()))
    assert counted == set(FAILURE_REASONS)


def test_the_openapi_document_does_not_say_options_are_ignored() -> None:
    text = (ROOT / "openapi" / "openapi.json").read_text()
    assert "ignored by methods" not in text
    options = json.loads(text)["components"]["schemas"]["Options"]
    assert "422" in options["description"]
