"""All service settings in one place: command-line flags and ``REACHAVOID_*`` environment variables.

Every field is settable from the environment as ``REACHAVOID_<NAME>`` (for
example ``REACHAVOID_WORKERS=4``); ``python -m service`` flags override them.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from worker.engine.model.options import DEFAULT_MEMORY_MB

from .keys import DEFAULT_NAME, Key, read_keys

__all__ = ["Settings"]


class Settings(BaseSettings):
    """Service configuration (see the README's configuration table)."""

    model_config = SettingsConfigDict(env_prefix="REACHAVOID_", extra="ignore")

    host: str = Field("127.0.0.1", description="Address to listen on.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port.")
    workers: int = Field(default_factory=lambda: os.cpu_count() or 1, ge=1,
                         description="Worker processes in the pool (default: the number of CPUs).")
    data_dir: Path = Field(Path("./data"), description="Directory of the SQLite job store `jobs.sqlite3`.")
    token: SecretStr | None = Field(None, description="Bearer token required on /v1/* and /underapprox; "
                                    "unset (the default) turns authentication off.")
    token_file: Path | None = Field(None, description="A file holding the bearer token (its surrounding "
                                    "whitespace ignored); overrides `token`.")
    keys_file: Path | None = Field(None, description="A file of API keys, one `name token` per line (optional "
                                   "`in_flight=N rate=R` after them): requests authenticate with `Authorization: "
                                   "Bearer <token>` and the key's name is the client in the fair share, the "
                                   "per-key metrics and the logs. `token` / `token_file` is one more key, "
                                   "named `default`.")
    key_max_in_flight: int = Field(64, ge=0, description="Computations one client (key, or remote address "
                                   "without keys) may have queued or running at once; past it 429 with "
                                   "Retry-After (0: unlimited; a key's `in_flight=` overrides it).")
    key_rate: float = Field(0.0, ge=0, description="Requests per second one client may send to /v1/* (a token "
                            "bucket holding up to max(1, rate)); past it 429 with Retry-After (0, the default: "
                            "unlimited; a key's `rate=` overrides it).")
    interactive_max_s: float = Field(0.5, gt=0, description="Computations predicted to take less than this many "
                                     "seconds run in the interactive lane, the others in the bulk lane "
                                     "(docs/operations.md).")
    anticipate_s: float = Field(0.02, ge=0, le=5, description="For this many seconds after a client's task "
                                "ends, the client keeps a worker of its lane in reserve for its next request: a "
                                "client already running tasks does not take it (0: no reserve; "
                                "docs/operations.md).")
    interactive_workers: int | None = Field(None, ge=1, description="Worker processes of the interactive lane "
                                            "(default: `workers`); the bulk lane has `workers` processes at a "
                                            "lower CPU priority.")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Comma-separated origins allowed by CORS; empty (the default) "
        "turns CORS off.")
    scheduler: str | None = Field(None, description="Address of a Dask scheduler (e.g. `tcp://10.0.0.5:8786`): "
                                  "run computations on that cluster instead of the local process pool "
                                  "(needs the `dask` extra); unset (the default) uses the local pool.")
    mp_context: Literal["forkserver", "spawn"] = Field("forkserver", description="Worker start method.")
    queue_size: int = Field(128, ge=0, description="Tasks that may wait for a worker beyond the ones running; "
                            "past that requests get 503 with Retry-After.")
    max_queue_wait_s: float = Field(60.0, gt=0, description="A synchronous request whose computation has not "
                                    "started on a worker this long after it was queued is cancelled with 503 "
                                    "and Retry-After (jobs wait as long as they need).")
    retry_after_s: int = Field(1, ge=1, description="Retry-After seconds sent with a 503.")
    timeout_grace_s: float = Field(10.0, ge=0, description="A computation running this long past its "
                                   "time_limit_s is killed (its worker replaced); a synchronous request "
                                   "then gets 504.")
    shutdown_grace_s: float = Field(5.0, ge=0, description="On shutdown, running work gets this long to "
                                    "finish and the process exits within it: what still runs 1 s before its "
                                    "end is cancelled (requests get 503, jobs are marked interrupted).")
    max_body_bytes: int = Field(4 * 2**20, ge=1024, description="Largest request body in bytes (413 above).")
    max_dim: int = Field(100, ge=1, description="Largest state, input or disturbance dimension (n, m, p).")
    max_horizon: int = Field(1000, ge=1, description="Largest horizon N.")
    max_dim_horizon: int = Field(10_000, ge=1, description="Largest n * N (the integration dimension).")
    max_batch: int = Field(4096, ge=1, description="Most initial states in one request (a 64 x 64 grid); "
                           "batches of 64 or more are split across the workers.")
    max_time_limit_s: float = Field(600.0, gt=0, description="Largest options.time_limit_s.")
    max_mc_samples: int = Field(10_000_000, ge=0, description="Largest options.mc_samples.")
    max_dp_cells: int = Field(4_000_000, ge=1, description="Largest DP state grid (cells over the bounding "
                              "box of the tube, padded by the disturbance kernel as the engine builds it).")
    max_dp_inputs: int = Field(10_000, ge=1, description="Largest DP input grid (points over the input "
                               "set's bounding box).")
    job_retention_s: float = Field(7 * 86400.0, gt=0, description="Finished jobs are deleted this long after "
                                   "they finished (default 7 days).")
    max_jobs: int = Field(10_000, ge=1, description="Most jobs stored; past it the oldest finished jobs are "
                          "deleted, and a new job gets 503 when all are unfinished.")
    system_retention_s: float = Field(30 * 86400.0, gt=0, description="Registered systems are deleted this long "
                                      "after registration (default 30 days).")
    max_systems: int = Field(1000, ge=1, description="Most registered systems (507 past it; DELETE frees one).")
    worker_memory_mb: int = Field(int(DEFAULT_MEMORY_MB), ge=64, description="Memory budget of one worker "
                                  "process in MB: a request whose estimated working set (point sets, "
                                  "precomputation, DP grids) exceeds it is refused with 422, and the worker's "
                                  "cache is bounded by it.")
    max_trajectories: int = Field(2000, ge=1, description="Most sampled runs in one POST /v1/trajectories.")
    max_result_mb: float = Field(32.0, gt=0, description="Largest response in MB (results of a batch, a DP "
                                 "value function); larger requests are refused with 422.")
    max_validation_lps: int = Field(2000, ge=1, description="Most linear programs validation may solve for one "
                                    "request (emptiness and DP bounding boxes of its polytopes).")
    header_timeout_s: float = Field(10.0, gt=0, description="A connection must complete its request head "
                                    "(request line and headers) within this many seconds, or it is closed.")
    body_timeout_s: float = Field(10.0, gt=0, description="A request body must arrive within this many seconds "
                                  "plus its size at min_body_rate (Content-Length, or the bytes so far when "
                                  "chunked), or the request gets 408 and its connection is closed.")
    min_body_rate: float = Field(256 * 1024.0, gt=0, description="The slowest body upload allowed, in bytes per "
                                 "second (see body_timeout_s): a 4 MB body has 10 + 16 s by default.")
    max_pending_body_bytes: int = Field(128 * 2**20, ge=1024, description="Bytes all request bodies still "
                                        "arriving may hold together (each counted at its Content-Length, at most "
                                        "max_body_bytes); a request past it gets 503 with Retry-After.")
    max_connections: int = Field(2048, ge=16, description="Open connections at most (lowered to fit the "
                                 "open-file limit); past it the oldest connection still waiting for its request "
                                 "head is closed to admit the new one.")
    max_header_bytes: int = Field(16384, ge=1024, description="Largest request head in bytes (400 above).")
    max_headers: int = Field(100, ge=8, description="Most request headers (431 above).")
    inline_body_bytes: int = Field(8192, ge=0, description="Bodies up to this size are decoded, validated and "
                                   "answered on the event loop (cheaper than a thread hop); larger ones in the "
                                   "request threads. 0 sends all to the threads.")
    request_threads: int = Field(2, ge=1, description="Threads that parse, validate and serialize request and "
                                 "response bodies off the event loop (more requests wait for one).")
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="Log level.")
    log_format: Literal["json", "text"] = Field("json", description="`json` (one object per line) or `text`.")

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, value: object) -> object:
        if isinstance(value, str):
            return [o.strip() for o in value.split(",") if o.strip()]
        return value

    @field_validator("token", "token_file", "keys_file", "scheduler", "interactive_workers", mode="before")
    @classmethod
    def _empty_is_none(cls, value: object) -> object:
        return None if value == "" else value

    @model_validator(mode="after")
    def _read_token_file(self) -> Settings:
        if self.token_file is not None:
            try:
                token = self.token_file.read_text().strip()
            except OSError as exc:
                raise ValueError(f"token_file: cannot read {self.token_file}: {exc.strerror}") from None
            if not token:
                raise ValueError(f"token_file: {self.token_file} is empty")
            self.token = SecretStr(token)
        self.keys()          # a keys file that cannot be read or parsed stops the start, naming the line
        return self

    def keys(self) -> list[Key]:
        """The API keys: the keys file's and ``token`` as the key ``default``; empty when authentication is off."""
        keys = read_keys(self.keys_file) if self.keys_file is not None else []
        if self.token is not None:
            token = self.token.get_secret_value()
            if any(k.token == token or k.name == DEFAULT_NAME for k in keys):
                raise ValueError(f"token: the key {DEFAULT_NAME!r} or its token is also in the keys file")
            keys.append(Key(DEFAULT_NAME, token))
        return keys

    @property
    def jobs_path(self) -> Path:
        return self.data_dir / "jobs.sqlite3"
