"""API keys and per-key limits: who a request is, and how much it may ask for at once.

A keys file (``--keys-file`` / ``REACHAVOID_KEYS_FILE``) has one key per line::

    # name  token                       optional limits
    planner-a  3f9c...e1
    loadtest   77ab...90  in_flight=4  rate=20

A request authenticates with ``Authorization: Bearer <token>``; the key's name is
the client's identity in the scheduler's fair share (:mod:`service.scheduler`),
in the per-key metrics and in the logs (never the token).  ``--token`` /
``--token-file`` is one more key, named ``default``.  Without any key the
remote address is the identity and nothing is authenticated.

Limits per key: computations in flight (queued or running; a job counts until it
ends) and requests per second on the protected paths (a token bucket of
``rate`` tokens a second holding up to ``max(1, rate)``); past either the answer is
429 with ``Retry-After``.
"""

from __future__ import annotations

import math
import re
import secrets
import threading
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["Key", "KeyLimits", "TooMany", "Keyring", "read_keys"]

_NAME = re.compile(r"^[A-Za-z0-9._:@\-]{1,64}$")
DEFAULT_NAME = "default"


@dataclass(frozen=True)
class Key:
    """A client: its name, its token, and its own limits (None: the server's defaults)."""

    name: str
    token: str
    in_flight: int | None = None
    rate: float | None = None


def read_keys(path: Path) -> list[Key]:
    """The keys of a keys file; ``ValueError`` naming the line at fault."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ValueError(f"keys_file: cannot read {path}: {exc.strerror}") from None
    keys: list[Key] = []
    for number, line in enumerate(text.splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        where = f"keys_file {path}, line {number}"
        if len(words) < 2:
            raise ValueError(f"{where}: expected 'name token [in_flight=N] [rate=R]'")
        name, token, extra = words[0], words[1], words[2:]
        if not _NAME.match(name):
            raise ValueError(f"{where}: a name is 1-64 of [A-Za-z0-9._:@-], got {name!r}")
        limits: dict[str, float] = {}
        for word in extra:
            field, _, value = word.partition("=")
            try:
                number_value = float(value)
            except ValueError:
                number_value = math.nan
            if field not in ("in_flight", "rate") or not (math.isfinite(number_value) and number_value > 0):
                raise ValueError(f"{where}: unknown or invalid limit {word!r} (in_flight=N, rate=R, both > 0)")
            limits[field] = number_value
        keys.append(Key(name, token, int(limits["in_flight"]) if "in_flight" in limits else None,
                        limits.get("rate")))
    names = [k.name for k in keys]
    tokens = [k.token for k in keys]
    if len(set(names)) < len(names) or len(set(tokens)) < len(tokens):
        raise ValueError(f"keys_file {path}: names and tokens must be unique")
    if not keys:
        raise ValueError(f"keys_file {path}: no keys")
    return keys


class Keyring:
    """The configured keys; :meth:`identify` maps an ``Authorization`` header to a key (constant-time compare)."""

    def __init__(self, keys: list[Key]) -> None:
        self.keys = keys
        self._by_name = {k.name: k for k in keys}

    def __bool__(self) -> bool:
        return bool(self.keys)

    def get(self, name: str) -> Key | None:
        return self._by_name.get(name)

    def identify(self, authorization: bytes) -> Key | None:
        """The key whose token the header carries (``Bearer <token>``, the scheme case-insensitive), or None."""
        scheme, _, credentials = authorization.strip().partition(b" ")
        if scheme.lower() != b"bearer":
            return None
        given = credentials.strip()
        found = None
        for key in self.keys:                # every token compared: the time does not say which matched
            if secrets.compare_digest(given, key.token.encode()):
                found = key
        return found


class TooMany(Exception):
    """A per-key limit is reached; retry after ``retry_after`` seconds."""

    def __init__(self, what: str, retry_after: float) -> None:
        super().__init__(what)
        self.retry_after = max(1, math.ceil(retry_after))


class KeyLimits:
    """Per key: computations in flight and a request rate (``0`` / ``0.0`` = unlimited)."""

    def __init__(self, keyring: Keyring, in_flight: int, rate: float) -> None:
        self.keyring = keyring
        self.default_in_flight = in_flight
        self.default_rate = rate
        self._lock = threading.Lock()
        self._in_flight: dict[str, int] = {}
        self._buckets: dict[str, tuple[float, float]] = {}    # name -> (tokens, at)

    def _limits(self, name: str) -> tuple[int, float]:
        key = self.keyring.get(name)
        in_flight = key.in_flight if key is not None and key.in_flight is not None else self.default_in_flight
        rate = key.rate if key is not None and key.rate is not None else self.default_rate
        return in_flight, rate

    def request(self, name: str) -> None:
        """Take one request from ``name``'s bucket; :class:`TooMany` when it is empty."""
        _, rate = self._limits(name)
        if rate <= 0:
            return
        now = time.monotonic()
        burst = max(1.0, rate)
        with self._lock:
            tokens, at = self._buckets.get(name, (burst, now))
            tokens = min(burst, tokens + (now - at) * rate)
            if tokens < 1.0:
                self._buckets[name] = (tokens, now)
                raise TooMany(f"more than {rate:g} requests per second (the key's rate limit)",
                              (1.0 - tokens) / rate)
            self._buckets[name] = (tokens - 1.0, now)
            if len(self._buckets) > 10_000:     # remote addresses come and go: forget the full buckets
                self._buckets = {k: v for k, v in self._buckets.items() if v[0] < burst}

    def enter(self, name: str) -> None:
        """One more computation of ``name`` in flight; :class:`TooMany` past its limit."""
        limit, _ = self._limits(name)
        with self._lock:
            count = self._in_flight.get(name, 0)
            if limit > 0 and count >= limit:
                raise TooMany(f"{count} computations of this client are queued or running (the key's limit "
                              f"is {limit})", 1.0)
            self._in_flight[name] = count + 1

    def leave(self, name: str) -> None:
        with self._lock:
            count = self._in_flight.get(name, 0) - 1
            if count > 0:
                self._in_flight[name] = count
            else:
                self._in_flight.pop(name, None)

    def in_flight(self) -> dict[str, int]:
        with self._lock:
            return dict(self._in_flight)
