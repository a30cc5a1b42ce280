"""A split batch answers in request order, however its parts finish.

The backend below runs each part for real (the worker's own entry point, in this process) but
finishes the parts in reverse order of submission: the last part is done before its
``submit`` returns, each earlier one 0.3 s after the next.  A merge that followed completion
order would put the last part's results first; the merge must follow the request.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from service import fanout
from service.models import UnderapproxRequest
from service.settings import Settings
from service.testing.servers import di_request
from service.validation import prepare
from worker import solve
from worker.engine.model.reference import double_integrator
from worker.execution import Task

pytestmark = pytest.mark.slow   # live servers, process pools or statistical runs: the full suite only

GAP_S = 0.3


class ReverseBackend:
    """An executor whose ``workers`` parts finish last-submitted first."""

    def __init__(self, workers: int) -> None:
        self.workers, self.capacity = workers, 4 * workers
        self._held: list[tuple[Task, Any]] = []

    def submit(self, fn: Callable[..., Any], payload: Any, *, task_id: str | None = None, **_lane: Any) -> Task:
        task = Task(task_id or "part")
        self._held.append((task, fn(payload)))
        if len(self._held) == self.workers:
            held, self._held = self._held[::-1], []
            held[0][0].future.set_result(held[0][1])        # the last part: done at once

            def rest() -> None:
                for t, result in held[1:]:
                    time.sleep(GAP_S)
                    t.future.set_result(result)
            threading.Thread(target=rest, daemon=True).start()
        return task


@pytest.mark.parametrize("workers", [3])
def test_split_batch_results_follow_the_request_not_the_completion_order(workers: int) -> None:
    axis = np.linspace(-0.9, 0.9, 8)
    X = [[float(a), float(b)] for a in axis for b in axis]          # 64 states: a batch that is split
    assert len(X) >= fanout.SPLIT_MIN
    payload = prepare(UnderapproxRequest.model_validate({**di_request("chance"), "x0": X}), Settings())
    composite = fanout.split_batch(ReverseBackend(workers), fanout.Route(1.0, 0.25, "bulk", "test"),  # type: ignore[arg-type]
                                   payload, "batch")
    merged = composite.future.result(timeout=60)
    results = merged.body["results"]
    assert [r["x0"] for r in results] == X
    assert merged.worker.parts == workers
    alone = solve(double_integrator(), np.array(X[::9]), "chance").results     # Boole's bound: deterministic
    assert [r["lower_bound"] for r in results[::9]] == pytest.approx([a.lower_bound for a in alone], abs=1e-12)
