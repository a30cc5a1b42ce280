"""Write (or ``--check``) the committed OpenAPI document ``openapi/openapi.json``.

    python -m service.openapi            # regenerate
    python -m service.openapi --check    # exit 1 if the committed file differs from the app
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .app import create_app
from .settings import Settings

__all__ = ["PATH", "document", "render"]

PATH = Path(__file__).resolve().parents[1] / "openapi" / "openapi.json"


def document() -> dict[str, Any]:
    """The app's OpenAPI document (it does not depend on the settings)."""
    return create_app(Settings()).openapi()


def render() -> str:
    return json.dumps(document(), indent=2, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m service.openapi", description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if the committed document is out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = PATH.read_text() if PATH.exists() else ""
        if current != text:
            print(f"{PATH} is out of date: run python -m service.openapi", file=sys.stderr)
            return 1
        return 0
    PATH.parent.mkdir(parents=True, exist_ok=True)
    PATH.write_text(text)
    print(f"wrote {PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
