"""Structured logs: one JSON object per line, carrying the request id of the request being served."""

from __future__ import annotations

import contextvars
import logging
import random
import re
import time
from typing import Any

import orjson

__all__ = ["JsonFormatter", "client", "configure_logging", "new_request_id", "random_id", "request_id"]

request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("request_id", default=None)
client: contextvars.ContextVar[str | None] = contextvars.ContextVar("client", default=None)
"""Who the request is: its API key's name (never the token), or its remote address without keys."""

_CLIENT_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
_STANDARD = set(vars(logging.makeLogRecord({}))) | {"message", "asctime", "color_message"}


def new_request_id(given: str | None) -> str:
    """The client's ``X-Request-ID`` when it is a sane token (<= 128 of [A-Za-z0-9._:-]), else a new one.

    New ids are 128 random bits from ``random`` (unique, not secret; ``os.urandom`` costs ~0.1 ms here).
    """
    if given and _CLIENT_ID.match(given):
        return given
    return random_id()


def random_id() -> str:
    """128 random bits as hex from ``random``: unique, not secret (``os.urandom``, as ``uuid.uuid4`` uses,
    took 0.14 ms a call in the server under load; a job's id, which is its capability, keeps uuid4)."""
    return f"{random.getrandbits(128):032x}"


class _RequestIdFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if not hasattr(record, "request_id"):
            record.request_id = request_id.get()
        if not hasattr(record, "key"):
            record.key = client.get()
        return True


class JsonFormatter(logging.Formatter):
    """``{"ts", "level", "logger", "msg", "request_id", "key", ...extra fields, "exc"?}``, written by orjson
    (the access log writes a line per request: 44 us with the stdlib's json and strftime, 21 us so)."""

    _second = -1
    _stamp = ""

    def _ts(self, created: float, msecs: float) -> str:
        second = int(created)
        if second != self._second:        # the date and time to the second change once a second
            self._second, self._stamp = second, time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(second))
        return f"{self._stamp}.{int(msecs):03d}Z"

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": self._ts(record.created, record.msecs),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key, value in vars(record).items():
            if key not in _STANDARD and value is not None:
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(out, default=str, option=orjson.OPT_NON_STR_KEYS).decode()


def _handler(fmt: str) -> logging.Handler:
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(
        "%(asctime)s %(levelname)s %(name)s [%(request_id)s] %(message)s"))
    handler.addFilter(_RequestIdFilter())
    return handler


def configure_logging(level: str = "info", fmt: str = "json") -> None:
    """Route the service's and uvicorn's loggers to stderr in ``fmt``.

    Neither format writes where a line was logged from, nor its thread or process, so the records
    do not look them up: finding the caller walks the stack, about 10 of the 44 us an access log
    line cost under the ASGI stack."""
    logging._srcfile = None          # type: ignore[attr-defined]  # the documented switch (logging's docs, "Optimization")
    logging.logThreads = logging.logProcesses = logging.logMultiprocessing = False
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.addHandler(_handler(fmt))
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
