"""A Python client for planners: :class:`Client` (sync) and :class:`AsyncClient`, with typed results.

    from service.client import Client

    with Client("http://127.0.0.1:8000") as client:
        answer = client.underapprox(request)          # an UnderapproxResponse
        print(answer.results[0].lower_bound)
        ranked = client.certify_candidates(request, plans)   # K candidate plans, best bound first

An initial state may be a point or a Gaussian belief ``{"mean": [...], "cov": [[...]]}``
(a state estimate): the bound is then over x0 and the disturbance together.

A request is an :class:`~service.models.UnderapproxRequest` or a plain mapping
of the same shape (numpy arrays are accepted anywhere a list is).  Errors::

    ServiceError                 any non-2xx answer: status, code, message, request_id, detail
     +-- InvalidRequestError     422, detail names each field at fault
     +-- UnauthorizedError       401
     +-- NotFoundError           404 (a job or registered system)
     +-- OverloadedError         503, retry_after seconds (retried automatically with retries=k)
     +-- ComputeError            500 / 504: the computation failed or ran out of time
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from typing import Any

import httpx
from pydantic import BaseModel

from .models import (
    Health,
    Job,
    JobCreated,
    QueryResult,
    ReachSetRequest,
    ReachSetResponse,
    Ready,
    RegisteredSystem,
    SystemSpec,
    TrajectoriesRequest,
    TrajectoriesResponse,
    UnderapproxRequest,
    UnderapproxResponse,
)

__all__ = ["AsyncClient", "BaseClient", "Client", "ComputeError", "InvalidRequestError", "NotFoundError",
           "OverloadedError", "PolicyRunner", "ServiceError", "UnauthorizedError", "blend_plan"]

Request = UnderapproxRequest | Mapping[str, Any]
_FINAL = {"succeeded", "failed", "cancelled", "interrupted"}


class ServiceError(Exception):
    """A non-2xx answer from the service."""

    def __init__(self, status: int, code: str, message: str, request_id: str | None = None,
                 detail: list[dict[str, Any]] | None = None, retry_after: float | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.request_id = request_id
        self.detail = detail or []
        self.retry_after = retry_after


class InvalidRequestError(ServiceError):
    """422: the request is invalid; ``detail`` holds one ``{"field", "msg", ...}`` per problem."""


class UnauthorizedError(ServiceError):
    """401: missing or wrong bearer token."""


class NotFoundError(ServiceError):
    """404: no such job."""


class OverloadedError(ServiceError):
    """503: the queue is full; ``retry_after`` seconds."""


class ComputeError(ServiceError):
    """500 or 504: the computation failed, its worker died, or it ran out of time."""


_BY_STATUS = {401: UnauthorizedError, 404: NotFoundError, 422: InvalidRequestError, 503: OverloadedError,
              500: ComputeError, 504: ComputeError}


def _jsonable(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json", exclude_none=True)
    if isinstance(value, Mapping):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return _jsonable(value.tolist())
    return value


def _raise_for(response: httpx.Response) -> None:
    if response.is_success:
        return
    try:
        body = response.json()
    except ValueError:
        body = {}
    if not isinstance(body, dict):
        body = {}
    cls = _BY_STATUS.get(response.status_code, ServiceError)
    raise cls(response.status_code, body.get("code", "error"), body.get("message", response.text[:200]),
              body.get("request_id") or response.headers.get("X-Request-ID"), body.get("detail"),
              _retry_seconds(response))


def _retry_seconds(response: httpx.Response) -> float | None:
    """The ``Retry-After`` header in seconds (None when absent or not a number)."""
    retry = response.headers.get("Retry-After")
    return float(retry) if retry and retry.replace(".", "", 1).isdigit() else None


class BaseClient:
    """What :class:`Client` and :class:`AsyncClient` share, everything but the I/O (as in httpx):
    headers, request bodies, error decoding, the 503 retry decision and the job-polling deadline."""

    def __init__(self, token: str | None, retries: int) -> None:
        self.retries = retries
        self._headers = {"Authorization": f"Bearer {token}"} if token else {}

    @staticmethod
    def _json(body: Any) -> Any:
        return None if body is None else _jsonable(body)

    def _retry_after(self, response: httpx.Response, attempt: int) -> float | None:
        """Seconds to wait before retrying ``response`` (an overloaded 503 with retries left), else None."""
        if response.status_code != 503 or attempt >= self.retries:
            return None
        return _retry_seconds(response) or 1.0

    @staticmethod
    def _with_policy(request: Request, policy: BaseModel | Mapping[str, Any]) -> dict[str, Any]:
        """``request`` as a body for certifying ``policy`` (method affine, no plan of its own)."""
        body = request.model_dump(mode="json", exclude_none=True) if isinstance(request, BaseModel) \
            else dict(request)
        body.pop("input_sequence", None)
        body.pop("input_sequences", None)
        given = _jsonable(policy)
        if isinstance(given, dict):     # an answer's policy: its saturation map is the request's input set's
            given = {k: v for k, v in given.items() if k not in ("saturation", "centre")}
        return {**body, "method": "affine", "policy": given}

    @staticmethod
    def _decode(response: httpx.Response) -> Any:
        """The JSON body of a 2xx answer; a :class:`ServiceError` subclass for any other."""
        _raise_for(response)
        return response.json()

    @staticmethod
    def _candidates(request: Request, plans: Any, simultaneous: bool) -> dict[str, Any]:
        """``request`` with ``plans`` as its ``input_sequences`` (and ``options.simultaneous`` when off)."""
        body = dict(_jsonable(request))
        body.pop("input_sequence", None)
        body["input_sequences"] = _jsonable(plans)
        if not simultaneous:
            body["options"] = {**body.get("options", {}), "simultaneous": False}
        return body

    @staticmethod
    def _ranked(answer: UnderapproxResponse) -> list[QueryResult]:
        """The candidates' results, the largest certified bound first (ties: the lower index)."""
        return sorted(answer.results, key=lambda r: (-(r.lower_bound or 0.0), r.candidate or 0))

    @staticmethod
    def _deadline(timeout: float | None) -> float | None:
        return None if timeout is None else time.monotonic() + timeout

    @staticmethod
    def _finished(job: Job, deadline: float | None, timeout: float | None) -> bool:
        """Whether polling can stop (the job is final); ``TimeoutError`` past the deadline."""
        if job.status in _FINAL:
            return True
        if deadline is not None and time.monotonic() > deadline:
            raise TimeoutError(f"job {job.id} still {job.status} after {timeout} s")
        return False


class Client(BaseClient):
    """Synchronous client.  ``retries``: how often to retry a 503 after its ``Retry-After``."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, token: str | None = None,
                 timeout: float = 120.0, retries: int = 0, transport: httpx.BaseTransport | None = None) -> None:
        super().__init__(token, retries)
        self._http = httpx.Client(base_url=base_url, headers=self._headers, timeout=timeout, transport=transport)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        attempt = 0
        while True:
            response = self._http.request(method, path, json=self._json(body))
            delay = self._retry_after(response, attempt)
            if delay is None:
                return self._decode(response)
            attempt += 1
            time.sleep(delay)

    def underapprox(self, request: Request) -> UnderapproxResponse:
        """Solve now (``POST /v1/underapprox``); each x0 a point or a belief ``{"mean", "cov"}``."""
        return UnderapproxResponse.model_validate(self._call("POST", "/v1/underapprox", request))

    def certify_candidates(self, request: Request, plans: Any, *, simultaneous: bool = True) -> list[QueryResult]:
        """Certify candidate plans (K of N x m) for the request's one x0 in one request, best bound first.

        Each result's ``candidate`` is its index in ``plans``.  With ``simultaneous`` (the default)
        each is certified at ``1 - (1 - c) / K``, so that the first one, picked *because* its bound is
        the largest, still holds at confidence c; ``simultaneous=False`` certifies each at c (right
        only when one candidate was chosen before asking).
        """
        return self._ranked(self.underapprox(self._candidates(request, plans, simultaneous)))

    def certify_policy(self, request: Request, policy: BaseModel | Mapping[str, Any]) -> UnderapproxResponse:
        """Certify a closed-loop ``policy`` for ``request``'s problem and x0 (method affine): the innovation
        form the service returns (``{"offsets", "feedback"}``, e.g. a result's ``policy``) or a tracking
        controller ``{"u_ref", "x_ref", "gain"}``.  The bound is for the saturated loop as flown."""
        return self.underapprox(self._with_policy(request, policy))

    def reach_set(self, request: ReachSetRequest | Mapping[str, Any]) -> ReachSetResponse:
        """A certified reach set now (``POST /v1/reach_sets``); plans for its points: :func:`blend_plan`."""
        return ReachSetResponse.model_validate(self._call("POST", "/v1/reach_sets", request))

    def trajectories(self, request: TrajectoriesRequest | Mapping[str, Any]) -> TrajectoriesResponse:
        """Sampled runs of a plan or policy, marked safe or failed (``POST /v1/trajectories``): pictures."""
        return TrajectoriesResponse.model_validate(self._call("POST", "/v1/trajectories", request))

    def submit_job(self, request: Request) -> JobCreated:
        """Queue a job (``POST /v1/jobs``)."""
        return JobCreated.model_validate(self._call("POST", "/v1/jobs", request))

    def get_job(self, job_id: str) -> Job:
        return Job.model_validate(self._call("GET", f"/v1/jobs/{job_id}"))

    def cancel_job(self, job_id: str) -> Job:
        return Job.model_validate(self._call("DELETE", f"/v1/jobs/{job_id}"))

    def wait_job(self, job_id: str, timeout: float | None = None, poll_s: float = 0.1) -> Job:
        """Poll until the job has finished (any final status); ``TimeoutError`` after ``timeout`` seconds."""
        deadline = self._deadline(timeout)
        while not self._finished(job := self.get_job(job_id), deadline, timeout):
            time.sleep(poll_s)
        return job

    def register_system(self, system: SystemSpec | Mapping[str, Any]) -> RegisteredSystem:
        """Store a system once (``POST /v1/systems``); pass ``.id`` as a request's ``system`` afterwards."""
        return RegisteredSystem.model_validate(self._call("POST", "/v1/systems", system))

    def get_system(self, system_id: str) -> RegisteredSystem:
        return RegisteredSystem.model_validate(self._call("GET", f"/v1/systems/{system_id}"))

    def health(self) -> Health:
        return Health.model_validate(self._call("GET", "/healthz"))

    def ready(self) -> Ready:
        return Ready.model_validate(self._call("GET", "/readyz"))


class AsyncClient(BaseClient):
    """Asynchronous client (the same methods as :class:`Client`, awaitable)."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", *, token: str | None = None,
                 timeout: float = 120.0, retries: int = 0,
                 transport: httpx.AsyncBaseTransport | None = None, limits: httpx.Limits | None = None) -> None:
        super().__init__(token, retries)
        self._http = httpx.AsyncClient(base_url=base_url, headers=self._headers, timeout=timeout,
                                       transport=transport, limits=limits or httpx.Limits())

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def _call(self, method: str, path: str, body: Any = None) -> Any:
        attempt = 0
        while True:
            response = await self._http.request(method, path, json=self._json(body))
            delay = self._retry_after(response, attempt)
            if delay is None:
                return self._decode(response)
            attempt += 1
            await asyncio.sleep(delay)

    async def underapprox(self, request: Request) -> UnderapproxResponse:
        return UnderapproxResponse.model_validate(await self._call("POST", "/v1/underapprox", request))

    async def certify_candidates(self, request: Request, plans: Any, *,
                                 simultaneous: bool = True) -> list[QueryResult]:
        """:meth:`Client.certify_candidates`: candidate plans for one x0, best certified bound first."""
        return self._ranked(await self.underapprox(self._candidates(request, plans, simultaneous)))

    async def certify_policy(self, request: Request, policy: BaseModel | Mapping[str, Any]) -> UnderapproxResponse:
        return await self.underapprox(self._with_policy(request, policy))

    async def reach_set(self, request: ReachSetRequest | Mapping[str, Any]) -> ReachSetResponse:
        return ReachSetResponse.model_validate(await self._call("POST", "/v1/reach_sets", request))

    async def trajectories(self, request: TrajectoriesRequest | Mapping[str, Any]) -> TrajectoriesResponse:
        return TrajectoriesResponse.model_validate(await self._call("POST", "/v1/trajectories", request))

    async def submit_job(self, request: Request) -> JobCreated:
        return JobCreated.model_validate(await self._call("POST", "/v1/jobs", request))

    async def get_job(self, job_id: str) -> Job:
        return Job.model_validate(await self._call("GET", f"/v1/jobs/{job_id}"))

    async def cancel_job(self, job_id: str) -> Job:
        return Job.model_validate(await self._call("DELETE", f"/v1/jobs/{job_id}"))

    async def wait_job(self, job_id: str, timeout: float | None = None, poll_s: float = 0.1) -> Job:
        deadline = self._deadline(timeout)
        while not self._finished(job := await self.get_job(job_id), deadline, timeout):
            await asyncio.sleep(poll_s)
        return job

    async def register_system(self, system: SystemSpec | Mapping[str, Any]) -> RegisteredSystem:
        return RegisteredSystem.model_validate(await self._call("POST", "/v1/systems", system))

    async def get_system(self, system_id: str) -> RegisteredSystem:
        return RegisteredSystem.model_validate(await self._call("GET", f"/v1/systems/{system_id}"))

    async def health(self) -> Health:
        return Health.model_validate(await self._call("GET", "/healthz"))

    async def ready(self) -> Ready:
        return Ready.model_validate(await self._call("GET", "/readyz"))


def blend_plan(reach_set: BaseModel | Mapping[str, Any], x0: Any, tol: float = 1e-7) -> list[list[float]]:
    """A plan for any ``x0`` of a reach set's hull: the vertices' plans blended with barycentric weights.

    The weights l >= 0, sum l = 1, sum l_i v_i = x0 come from a linear program; the plan
    sum l_i U_i lies in the input set (it is convex) and, by the joint log-concavity of the
    probability, succeeds with probability at least the threshold from x0.  Certify it with
    ``/v1/underapprox`` (``input_sequence``).  ``ValueError`` when x0 is not in the hull (up
    to ``tol`` times the vertices' scale).  Needs numpy and scipy (imported here, not with the client).
    """
    import numpy as np
    from scipy.optimize import linprog

    body = reach_set.model_dump() if isinstance(reach_set, BaseModel) else reach_set
    vertices = body["vertices"]
    if not vertices:
        raise ValueError("the reach set has no vertices")
    V = np.array([v["x0"] for v in vertices], dtype=float)          # K x n
    plans = np.array([v["input_sequence"] for v in vertices], dtype=float)   # K x N x m
    x = np.asarray(x0, dtype=float).reshape(-1)
    K, n = V.shape
    # minimize the L1 residual |V^T l - x| over the simplex: zero exactly when x is in the hull
    c = np.concatenate([np.zeros(K), np.ones(2 * n)])
    A_eq = np.block([[V.T, np.eye(n), -np.eye(n)], [np.ones((1, K)), np.zeros((1, 2 * n))]])
    b_eq = np.concatenate([x, [1.0]])
    res = linprog(c, A_eq=A_eq, b_eq=b_eq, bounds=[(0, None)] * (K + 2 * n), method="highs")
    scale = 1.0 + float(np.abs(V).max())
    if res.status != 0 or res.fun > tol * scale:
        raise ValueError(f"x0 is not in the reach set's hull (distance {res.fun:.3g} in the L1 norm)")
    weights = np.clip(res.x[:K], 0.0, None)
    weights /= weights.sum()
    U = np.tensordot(weights, plans, axes=1)
    # rounding must not leave the range the vertex plans span (each of them is feasible)
    blended: list[list[float]] = np.clip(U, plans.min(axis=0), plans.max(axis=0)).tolist()
    return blended


class PolicyRunner:
    """Applies an affine disturbance-feedback policy (``method: "affine"``) step by step::

        runner = PolicyRunner.from_request(result.policy, request)
        x = x0
        for k in range(horizon):
            u = runner.input(x)          # x_k as observed -> u_k, always inside the input set
            x = plant(x, u)              # the real system moves (disturbed)

    ``u_k = sat(d_k + X_k x_0 + sum_{j<k} K_{k,j} e_j)`` with the innovations ``e_j = x_{j+1} - A_j x_j - B_j u_j``
    computed from the observed states and the inputs actually applied, and ``X_k`` the policy's
    ``x0_feedback`` on the observed initial state (an answer for a belief x0 has one); ``sat`` is the map the
    answer certifies (its ``saturation``): clipping for a box input set, for a polytope the pull
    toward the ``centre`` the answer gives.  Needs numpy, imported here.
    """

    def __init__(self, policy: BaseModel | Mapping[str, Any], A: Any, B: Any,
                 input_set: BaseModel | Mapping[str, Any]) -> None:
        import numpy as np

        body = policy.model_dump() if isinstance(policy, BaseModel) else policy
        self._d = np.asarray(body["offsets"], dtype=float)
        self._K = np.asarray(body["feedback"], dtype=float)
        N, m = self._d.shape
        A_, B_ = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
        self._A = A_ if A_.ndim == 3 else np.broadcast_to(A_, (N, *A_.shape))
        self._B = B_ if B_.ndim == 3 else np.broadcast_to(B_, (N, *B_.shape))
        self._n = self._A.shape[1]
        if self._K.shape != (N * m, N * self._n):
            raise ValueError(f"policy.feedback: expected {N * m} x {N * self._n}, got {self._K.shape}")
        X = body.get("x0_feedback")
        self._X = np.zeros((N * m, self._n)) if X is None else np.asarray(X, dtype=float)
        if self._X.shape != (N * m, self._n):
            raise ValueError(f"policy.x0_feedback: expected {N * m} x {self._n}, got {self._X.shape}")
        self._x0: Any = None
        s = input_set.model_dump() if isinstance(input_set, BaseModel) else input_set
        self._H: np.ndarray | None
        if s.get("H") is not None:
            if body.get("centre") is None:
                raise ValueError("policy.centre: a policy for a polytope input set carries its centre (the answer "
                                 "of this service does)")
            self._H, self._g = np.asarray(s["H"], dtype=float), np.asarray(s["g"], dtype=float)
            self._centre = np.asarray(body["centre"], dtype=float)
        else:
            self._lo = np.array([-np.inf if v is None else v for v in s["lower"]], dtype=float)
            self._hi = np.array([np.inf if v is None else v for v in s["upper"]], dtype=float)
            self._H = None
        self._e = np.zeros(N * self._n)
        self._k = 0
        self._last: tuple[Any, Any] | None = None

    @classmethod
    def from_request(cls, policy: BaseModel | Mapping[str, Any], request: Request) -> PolicyRunner:
        """The runner for a policy answered to ``request`` (whose ``system`` must be given inline)."""
        body = request.model_dump() if isinstance(request, BaseModel) else request
        system = body["system"]
        if isinstance(system, str):
            raise ValueError("system: a registered id; construct PolicyRunner(policy, A, B, input_set) instead")
        return cls(policy, system["A"], system["B"], body["input_set"])

    def _saturate(self, v: Any) -> Any:
        import numpy as np
        if self._H is None:
            return np.clip(v, self._lo, self._hi)
        c = self._centre
        t = float(np.max(self._H @ (v - c) / (self._g - self._H @ c)))
        if t <= 1.0:
            return v
        u = c + (v - c) / t * (1.0 - 1e-12)
        return u if np.all(self._H @ u <= self._g) else c

    def input(self, x: Any) -> list[float]:
        """The input for the observed state ``x`` of the current step (then the step advances)."""
        import numpy as np
        x = np.asarray(x, dtype=float).reshape(-1)
        k, n = self._k, self._n
        m = self._d.shape[1]
        if k >= self._d.shape[0]:
            raise IndexError("the policy's horizon is over")
        if self._last is not None:
            x_prev, u_prev = self._last
            self._e[(k - 1) * n:k * n] = x - self._A[k - 1] @ x_prev - self._B[k - 1] @ u_prev
        else:
            self._x0 = x
        v = self._d[k] + self._X[k * m:(k + 1) * m] @ self._x0 + self._K[k * m:(k + 1) * m] @ self._e
        u = self._saturate(v)
        self._last = (x, u)
        self._k += 1
        return [float(a) for a in u]
