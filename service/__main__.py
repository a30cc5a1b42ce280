"""``python -m service``: serve the API with uvicorn (flags override ``REACHAVOID_*`` variables).

The job store is checked and the socket bound before the worker pool starts: a damaged store, a data
dir that is a file or a port in use ends the start at once with one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from typing import NoReturn

from pydantic import ValidationError

from .db import StoreUnusable, check_db
from .logs import configure_logging
from .server import Server, bind, config, return_freed_memory
from .settings import Settings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m service", description="Reach-avoid verification service. "
                                     "Every flag can also be set as REACHAVOID_<FLAG> in the environment.")
    parser.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default 8000)")
    parser.add_argument("--workers", type=int, help="worker processes (default: the number of CPUs)")
    parser.add_argument("--scheduler", help="run on the Dask cluster of this scheduler, e.g. tcp://host:8786 "
                        "(default: a local process pool)")
    parser.add_argument("--data-dir", help="directory of the SQLite job store (default ./data)")
    parser.add_argument("--token-file", help="require the bearer token in this file on /v1/* and /underapprox "
                        "(default: off; or set REACHAVOID_TOKEN; a token on the command line would show in ps)")
    parser.add_argument("--keys-file", help="API keys, one 'name token' per line: each key is a client with its "
                        "fair share and limits (or set REACHAVOID_KEYS_FILE; docs/operations.md)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"], help="default info")
    args = parser.parse_args(argv)
    try:
        settings = Settings(**{k: v for k, v in vars(args).items() if v is not None})
    except ValidationError as exc:
        parser.error("; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors()))
    configure_logging(settings.log_level, settings.log_format)
    # what can stop a start is checked before the pool starts: one line naming what to fix, exit code 2
    try:
        check_db(settings.jobs_path)
    except StoreUnusable as exc:
        _fail(str(exc))
    try:
        sock = bind(settings)
    except OSError as exc:
        _fail(f"cannot listen on {settings.host}:{settings.port}: {exc.strerror or exc}; stop the process using "
              "the port or pass another --port")
    return_freed_memory()
    from .app import create_app  # the engine's imports (seconds): after the checks

    app = create_app(settings)
    Server(config(app, settings), app).run(sockets=[sock])


def _fail(message: str) -> NoReturn:
    print(f"python -m service: error: {message}", file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    main(sys.argv[1:])
