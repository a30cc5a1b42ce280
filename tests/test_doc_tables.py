"""The docs' generated tables (methods, options, ...) match the code they are generated from."""

from __future__ import annotations

import pytest

from service import doctables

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
