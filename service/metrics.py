"""Prometheus metrics, in a registry of the app's own (several apps can live in one process)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

__all__ = ["FAILURE_REASONS", "Metrics"]

FAILURE_REASONS = {
    "timeout": "no result within the time limit plus timeout_grace_s (the worker was stopped), or a DP past its limit",
    "worker_died": "the worker process died under the computation",
    "error": "the computation raised anything but the engine's InvalidProblem (a 500 compute_error)",
    "client_gone": "the client closed the connection before the answer; the computation was cancelled",
    "queue_wait": "no worker became free within max_queue_wait_s (a 503)",
}
"""The reasons ``reachavoid_compute_failures_total`` counts, and when."""

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300)


class Metrics:
    """The service's metrics; ``render()`` gives the exposition text."""

    def __init__(self, in_flight: Callable[[], float], capacity: Callable[[], float]) -> None:
        r = self.registry = CollectorRegistry()
        self.request_seconds = Histogram(
            "reachavoid_http_request_duration_seconds", "HTTP request latency by route and status.",
            ["method", "route", "status"], buckets=_LATENCY_BUCKETS, registry=r)
        self.compute_seconds = Histogram(
            "reachavoid_compute_seconds", "Seconds a worker spent on a computation, by method.",
            ["method"], buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_seconds = Histogram(
            "reachavoid_queue_seconds", "Seconds a computation waited for a worker.",
            buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_depth = Gauge("reachavoid_queue_depth", "Computations queued or running.", registry=r)
        self.queue_depth.set_function(in_flight)
        self.queue_capacity = Gauge("reachavoid_queue_capacity", "Computations that may be queued or running.",
                                    registry=r)
        self.queue_capacity.set_function(capacity)
        self.rejections = Counter("reachavoid_rejections_total", "Requests refused, by reason.", ["reason"],
                                  registry=r)
        self.cache = Counter("reachavoid_cache_lookups_total",
                             "Per-system precomputation cache lookups, by result (hit or miss).", ["result"],
                             registry=r)
        self.failures = Counter("reachavoid_compute_failures_total",
                                f"Computations that failed, by reason ({', '.join(FAILURE_REASONS)}).", ["reason"],
                                registry=r)
        self.jobs = Counter("reachavoid_jobs_finished_total", "Jobs finished, by final status.", ["status"],
                            registry=r)

    def observe_result(self, method: str, compute_s: float, queue_s: float, cache_hit: bool | None = None) -> None:
        """A finished computation; ``cache_hit`` None: it looked nothing up in the cache (a reach set)."""
        self.compute_seconds.labels(method).observe(compute_s)
        self.queue_seconds.observe(queue_s)
        if cache_hit is not None:
            self.cache.labels("hit" if cache_hit else "miss").inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
