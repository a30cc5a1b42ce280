"""Prometheus metrics, in a registry of the app's own (several apps can live in one process)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

__all__ = ["FAILURE_REASONS", "Metrics"]

FAILURE_REASONS = {
    "timeout": "no result within the time limit plus timeout_grace_s (the worker was stopped), or a DP past its limit",
    "worker_died": "the worker process died under the computation",
    "error": "the computation raised anything but the engine's InvalidProblem (a 500 compute_error)",
    "client_gone": "the client closed the connection before the answer; the computation was cancelled",
    "queue_wait": "no worker became free within max_queue_wait_s (a 503)",
}
"""The reasons ``reachavoid_compute_failures_total`` counts, and when."""

_MAX_CLIENT_LABELS = 256     # distinct clients labelled in the per-key metrics; the rest share "other"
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
        self.key_requests = Counter("reachavoid_key_requests_total", "Requests to /v1/* by client (API key name, "
                                    "or remote address without keys) and status (429: a per-key limit).",
                                    ["key", "status"], registry=r)
        self.key_computations = Counter("reachavoid_key_computations_total", "Computations queued, by client and "
                                        "lane.", ["key", "lane"], registry=r)
        self.key_compute_seconds = Counter("reachavoid_key_compute_seconds_total", "Seconds from queueing to the "
                                           "end of computations, by client.", ["key"], registry=r)
        self._labels: set[str] = set()
        self._labels_lock = threading.Lock()

    def client_label(self, name: str) -> str:
        """``name`` as a metric label: the first 256 distinct clients by name, the others ``other``."""
        with self._labels_lock:
            if name in self._labels or len(self._labels) < _MAX_CLIENT_LABELS:
                self._labels.add(name)
                return name
        return "other"

    def watch(self, lanes: Callable[[], dict[str, dict[str, int]]], in_flight: Callable[[], dict[str, int]]) -> None:
        """Gauges read at each scrape: the lanes' running and queued tasks, each client's computations in flight."""
        self.registry.register(_Live(lanes, in_flight, self.client_label))

    def observe_result(self, method: str, compute_s: float, queue_s: float, cache_hit: bool | None = None) -> None:
        """A finished computation; ``cache_hit`` None: it looked nothing up in the cache (a reach set)."""
        self.compute_seconds.labels(method).observe(compute_s)
        self.queue_seconds.observe(queue_s)
        if cache_hit is not None:
            self.cache.labels("hit" if cache_hit else "miss").inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _Live(Collector):
    def __init__(self, lanes: Callable[[], dict[str, dict[str, int]]], in_flight: Callable[[], dict[str, int]],
                 label: Callable[[str], str]) -> None:
        self.lanes, self.in_flight, self.label = lanes, in_flight, label

    def collect(self) -> Iterator[Metric]:
        tasks = GaugeMetricFamily("reachavoid_lane_tasks", "Tasks of a lane, running or queued.",
                                  labels=["lane", "state"])
        for lane, figures in self.lanes().items():
            tasks.add_metric([lane, "running"], figures["running"])
            tasks.add_metric([lane, "queued"], figures["queued"])
        yield tasks
        per_key = GaugeMetricFamily("reachavoid_key_in_flight", "Computations of a client queued or running.",
                                    labels=["key"])
        totals: dict[str, int] = {}
        for name, count in self.in_flight().items():
            label = self.label(name)
            totals[label] = totals.get(label, 0) + count
        for label, count in totals.items():
            per_key.add_metric([label], count)
        yield per_key
