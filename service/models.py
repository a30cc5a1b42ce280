"""Request and response bodies (pydantic v2); the OpenAPI document is generated from these.

Numbers are strict floats (``true`` is not a number, ``"1.5"`` is not either) that
must be finite, and lax integers (``10`` and ``10.0`` are integers; booleans and
strings are not).  Structural checks live here; checks that relate fields to each
other (shapes against n, m, p and the horizon) and the server's limits are in
:mod:`service.validation`.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Strict,
    StrictBool,
    Tag,
)
from pydantic_core import PydanticCustomError

from worker.engine.methods import DEFAULT, REGISTRY
from worker.engine.model.disturbances import DISTURBANCES
from worker.engine.model.options import CONSTRAINTS, Interval
from worker.engine.model.options import Options as _EngineOptions

__all__ = [
    "DISTURBANCE_TYPES", "UNION_TAGS", "BoxSet", "Cache", "DPGrid", "ErrorItem", "ErrorResponse", "GaussianDisturbance",
    "GaussianBelief", "GaussianMixtureDisturbance", "Health", "LaplaceDisturbance", "SamplesDisturbance",
    "StudentTDisturbance", "UniformDisturbance",
    "Job", "JobCreated", "JobError", "JobStatus", "Options", "Policy", "PolytopeSet", "QueryResult", "Ready",
    "RegisteredSystem", "SystemId", "SystemSpec", "Timing", "UnderapproxRequest", "UnderapproxResponse",
    "JobRequest", "ProblemSpec", "ReachAnchor", "ReachPolytope", "ReachSetJob", "ReachSetRequest", "ReachSetResponse",
    "ReachTiming", "ReachVertex", "SliceSpec", "UnderapproxJob",
    "FeedbackPolicy", "TrajectoriesRequest", "TrajectoriesResponse", "TrajectoryTiming",
]


def _integer(value: Any) -> Any:
    if isinstance(value, bool | str):
        raise PydanticCustomError("int_type", "Input should be a valid integer")
    return value


Finite = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Bound = Finite | None
Vector = Annotated[list[Finite], Field(min_length=1, fail_fast=True)]
Matrix = Annotated[list[Vector], Field(min_length=1, fail_fast=True)]
# fail_fast: a list reports its first bad entry only, so a huge malformed array costs one error, not millions
PositiveSpacing = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]


def _matrix_or_list(value: Any) -> str:
    if isinstance(value, list) and value and isinstance(value[0], list) and value[0] \
            and isinstance(value[0][0], list):
        return "per_step"
    return "matrix"


def _point_or_batch(value: Any) -> str:
    if isinstance(value, dict | GaussianBelief):
        return "belief"
    if isinstance(value, list) and value and isinstance(value[0], dict | GaussianBelief):
        return "beliefs"
    return "batch" if isinstance(value, list) and value and isinstance(value[0], list) else "point"


def _not_mixed(value: Any) -> Any:
    """A list of initial states is all points or all beliefs."""
    if isinstance(value, list) and len({isinstance(v, dict) for v in value if isinstance(v, dict | list)}) > 1:
        raise PydanticCustomError("x0_mixed", "a list of initial states must be all points or all beliefs "
                                  "({mean, cov}), not a mix")
    return value


def _set_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "polytope" if "H" in value or "g" in value else "box"
    return "polytope" if hasattr(value, "H") else "box"   # a model instance, when serializing


def _spacing_kind(value: Any) -> str:
    return "per_axis" if isinstance(value, list) else "one"


MatrixOrList = Annotated[
    Annotated[Matrix, Tag("matrix")]
    | Annotated[Annotated[list[Matrix], Field(min_length=1, fail_fast=True)], Tag("per_step")],
    Discriminator(_matrix_or_list),
    Field(description="A matrix (time-invariant) or a list of `horizon` matrices (time-varying), row-major."),
]
Spacing = Annotated[
    Annotated[PositiveSpacing, Tag("one")]
    | Annotated[Annotated[list[PositiveSpacing], Field(min_length=1)], Tag("per_axis")],
    Discriminator(_spacing_kind),
]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class BoxSet(_Model):
    """The box `lower <= x <= upper`; `null` on a side means unbounded there (JSON has no infinity)."""

    lower: Annotated[list[Bound], Field(min_length=1, fail_fast=True)]
    upper: Annotated[list[Bound], Field(min_length=1, fail_fast=True)]


class PolytopeSet(_Model):
    """The polytope `H x <= g` (may be unbounded, e.g. a slab; must not be empty)."""

    H: Matrix
    g: Vector


ConvexSet = Annotated[
    Annotated[BoxSet, Tag("box")] | Annotated[PolytopeSet, Tag("polytope")],
    Discriminator(_set_kind),
]


class GaussianDisturbance(_Model):
    """`w ~ N(mean, cov)`: `cov` symmetric positive semidefinite (singular allowed), checked to a
    relative eigenvalue tolerance of 1e-9."""

    type: Literal["gaussian"]
    mean: Vector
    cov: Matrix


class StudentTDisturbance(_Model):
    """Multivariate t with location `mean`, PSD `scale` matrix and `dof` degrees of freedom."""

    type: Literal["student_t"]
    mean: Vector
    scale: Matrix
    dof: Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]


class LaplaceDisturbance(_Model):
    """Independent coordinates `w_i ~ Laplace(mean_i, scale_i)`, `scale_i > 0`."""

    type: Literal["laplace"]
    mean: Vector
    scale: Vector


class UniformDisturbance(_Model):
    """Uniform on the box `lower <= w <= upper`."""

    type: Literal["uniform"]
    lower: Vector
    upper: Vector


class GaussianMixtureDisturbance(_Model):
    """`sum_k weights_k N(means_k, covs_k)`; weights >= 0 summing to 1."""

    type: Literal["gaussian_mixture"]
    weights: Vector
    means: Matrix
    covs: Annotated[list[Matrix], Field(min_length=1, fail_fast=True)]


class SamplesDisturbance(_Model):
    """The empirical distribution of i.i.d. draws, one row of p numbers each (at least 200 rows)."""

    type: Literal["samples"]
    samples: Matrix


Disturbance = Annotated[
    GaussianDisturbance | StudentTDisturbance | LaplaceDisturbance | UniformDisturbance
    | GaussianMixtureDisturbance | SamplesDisturbance,
    Field(discriminator="type"),
]
DISTURBANCE_TYPES = tuple(DISTURBANCES)
"""The `type` tags of :data:`Disturbance`, from the engine's registry (a test checks every model against
its engine type's ``FIELDS``; the exact Genz estimator is Gaussian-only, the others are sampled)."""


class GaussianBelief(_Model):
    """An uncertain initial state `x0 ~ N(mean, cov)` (`cov` symmetric PSD, singular allowed): the answer
    is then the probability over x0 and the disturbance together, x0 in the safe set included."""

    mean: Vector
    cov: Matrix


class SystemSpec(_Model):
    """`x_{k+1} = A_k x_k + B_k u_k + F_k w_k` with `w_k` i.i.d."""

    A: MatrixOrList
    B: MatrixOrList
    F: MatrixOrList | None = Field(None, description="n x p (or a list of them); omitted means the identity.")
    disturbance: Disturbance


_ENGINE = _EngineOptions()
LaxInt = Annotated[int, BeforeValidator(_integer)]


def _option(name: str) -> Any:
    """The request field of option ``name``: the engine's default, bounds and description (one declaration,
    :data:`worker.engine.model.options.CONSTRAINTS`), and which methods read it."""
    c = CONSTRAINTS[name]
    extra: dict[str, Any] = {}
    if isinstance(c, Interval):
        extra = dict(c.bounds())
        if c.kind is float:
            extra.update(strict=True, allow_inf_nan=False)
    users = [m.name for m in REGISTRY.values() if name in m.options]
    return Field(getattr(_ENGINE, name), description=f"{c.description} Read by: {', '.join(users)}.", **extra)


class Options(_Model):
    """Solver options; the defaults and bounds are the engine's.  Each method reads only some of them:
    giving one that the method does not read is a 422 naming it (see the methods table)."""

    confidence: float = _option("confidence")
    time_limit_s: float = _option("time_limit_s")
    seed: LaxInt = _option("seed")
    tolerance: float = _option("tolerance")
    randomizations: LaxInt = _option("randomizations")
    optimizer_points: LaxInt = _option("optimizer_points")
    min_points: LaxInt = _option("min_points")
    max_points: LaxInt = _option("max_points")
    max_iterations: LaxInt = _option("max_iterations")
    mc_samples: LaxInt = _option("mc_samples")
    grid_spacing: Spacing = _option("grid_spacing")
    input_spacing: Spacing = _option("input_spacing")
    disturbance_sigmas: float = _option("disturbance_sigmas")
    return_value_function: StrictBool = _option("return_value_function")
    simultaneous: StrictBool = _option("simultaneous")


if TYPE_CHECKING:
    MethodName = str
    ReachMethodName = str
else:   # the registered methods, as a Literal (pydantic validates it and the OpenAPI lists it)
    MethodName = Literal[tuple(REGISTRY)]
    ReachMethodName = Literal[tuple(name for name, m in REGISTRY.items() if m.reach_options is not None)]


def _methods_text(reach: bool = False) -> str:
    return "; ".join(f"`{m.name}`: {m.summary.rstrip('.')}" for m in REGISTRY.values()
                     if not reach or m.reach_options is not None)


def _count_or_vectors(value: Any) -> str:
    return "vectors" if isinstance(value, list) else "count"


def _system_kind(value: Any) -> str:
    return "ref" if isinstance(value, str) else "spec"


SystemId = Annotated[str, Field(pattern=r"^sys_[0-9a-f]{24}$", description="The id of a system registered "
                                "with `POST /v1/systems`.")]


class RegisteredSystem(BaseModel):
    """A system stored by `POST /v1/systems`; requests may give its `id` as `system`."""

    id: str
    system: SystemSpec


class ProblemSpec(_Model):
    """What every computation is about: a system, a horizon and the sets (the fields requests share)."""

    system: Annotated[
        Annotated[SystemSpec, Tag("spec")] | Annotated[SystemId, Tag("ref")],
        Discriminator(_system_kind),
        Field(description="The system, or the id of one registered with `POST /v1/systems`."),
    ]
    horizon: Annotated[int, Field(ge=1), BeforeValidator(_integer)] = Field(
        description="N, the number of steps (at most the server's max_horizon, default 1000).")
    input_set: ConvexSet
    safe_set: ConvexSet | None = Field(None, description="S: x_1..x_{N-1} (and x0) must lie in it. "
                                       "Give safe_set and target_set, or tube.")
    target_set: ConvexSet | None = Field(None, description="T: x_N must lie in it.")
    tube: Annotated[list[ConvexSet], Field(min_length=1, fail_fast=True)] | None = Field(
        None, description="K_1..K_N, one set per step, instead of safe_set and target_set.")


class FeedbackPolicy(_Model):
    """An affine disturbance-feedback policy, as method `affine` returns it (`Policy`): a returned policy
    can be sent back as is.  The saturation is always the input set's own (the fields saying which are
    checked against it)."""

    offsets: Matrix = Field(description="N rows of m: d_k.")
    feedback: Matrix = Field(description="(N m) x (N n): block (k, j) = K_{k,j}, zero for j >= k (causal).")
    x0_feedback: Matrix | None = Field(None, description="(N m) x n: block k = X_k, the reaction of u_k to the "
                                       "observed initial state x_0 (null: none; as returned for a belief x0).")
    saturation: Literal["clip", "radial"] | None = Field(None, description="As returned: `clip` (a box input "
                                                         "set) or `radial` (a polytope); must match the input set.")
    centre: Vector | None = Field(None, description="As returned: the polytope's Chebyshev centre (m entries).")


class TrackingPolicy(_Model):
    """A tracking controller `u_k = sat(u_ref[k] + gain[k] (x_k - x_ref[k]))` on the state x_k reached."""

    u_ref: Matrix = Field(description="N rows of m: the reference inputs.")
    x_ref: Matrix = Field(description="N rows of n: the reference states x_ref[0..N-1].")
    gain: Annotated[list[Matrix], Field(min_length=1, fail_fast=True)] = Field(
        description="N matrices of m x n: the feedback gains K_k.")


def _policy_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "tracking" if {"u_ref", "x_ref", "gain"} & set(value) else "innovation"
    return "tracking" if hasattr(value, "gain") else "innovation"


GivenPolicy = Annotated[
    Annotated[FeedbackPolicy, Tag("innovation")] | Annotated[TrackingPolicy, Tag("tracking")],
    Discriminator(_policy_kind),
    Field(description="Method affine: certify this closed-loop policy instead of optimizing one, in "
          "innovation form (`offsets`, `feedback`) or tracking form (`u_ref`, `x_ref`, `gain`)."),
]


class UnderapproxRequest(ProblemSpec):
    """One query: a system, a horizon, the sets, one or more initial states, a method."""

    x0: Annotated[
        Annotated[Vector, Tag("point")]
        | Annotated[Annotated[list[Vector], Field(min_length=1, fail_fast=True)], Tag("batch")]
        | Annotated[GaussianBelief, Tag("belief")]
        | Annotated[Annotated[list[GaussianBelief], Field(min_length=1, fail_fast=True)], Tag("beliefs")],
        Discriminator(_point_or_batch),
        BeforeValidator(_not_mixed),
        Field(description="One initial state, or a list of them (a batch shares all precomputation); each "
              "may be a Gaussian belief `{mean, cov}` instead of a point (methods ftbu, chance and affine)."),
    ]
    input_sequence: Matrix | None = Field(None, description="N rows of m inputs: certify this plan instead "
                                          "of optimizing (methods ftbu and chance).")
    input_sequences: Annotated[list[Matrix], Field(min_length=1, fail_fast=True)] | None = Field(
        None, description="K candidate plans (each N rows of m) for one x0: one result per candidate "
        "(`candidate` is its index), certified together (see `options.simultaneous`); methods ftbu and chance.")
    policy: GivenPolicy | None = None
    method: MethodName = Field(DEFAULT, description=_methods_text())
    options: Options = Field(default_factory=Options)


class SliceSpec(_Model):
    """The initial states with `E x0 = f` (e.g. fixed initial velocities): q rows of n entries."""

    E: Matrix
    f: Vector


class ReachSetRequest(ProblemSpec):
    """A stochastic reach set: the initial states (in a slice) that succeed with probability >= threshold."""

    threshold: Annotated[float, Strict(), Field(gt=0, lt=1, allow_inf_nan=False)] = Field(
        description="theta: the set's initial states succeed with probability at least this.")
    slice: SliceSpec | None = Field(None, description="Only initial states with E x0 = f (default: all of R^n).")
    directions: Annotated[
        Annotated[int, Field(ge=2, le=1024), BeforeValidator(_integer), Tag("count")]
        | Annotated[Annotated[list[Vector], Field(min_length=1, max_length=1024)], Tag("vectors")],
        Discriminator(_count_or_vectors),
        Field(description="How many ray directions, spread evenly over the slice (in two dimensions evenly "
              "spaced angles; in one, +-1), or the directions themselves (nonzero vectors with E d = 0)."),
    ] = 20
    method: ReachMethodName = Field(DEFAULT, description="The method certifying each vertex: "
                                    + _methods_text(reach=True))
    options: Options = Field(default_factory=Options, description="As for `/v1/underapprox`; `confidence` "
                             "is for the whole set (each of K vertices is certified at 1 - (1 - c)/K).")


class TrajectoriesRequest(ProblemSpec):
    """Sampled runs of a plan or a policy from one initial state, for pictures (not a certificate)."""

    x0: Vector
    input_sequence: Matrix | None = Field(None, description="N rows of m inputs (an open-loop plan, e.g. a "
                                          "result's `input_sequence`); give this or `policy`.")
    policy: FeedbackPolicy | None = Field(None, description="An affine policy (a result's `policy`), its inputs "
                                          "saturated into the input set; give this or `input_sequence`.")
    samples: Annotated[int, Field(ge=1), BeforeValidator(_integer)] = Field(
        300, description="Runs to simulate (at most the server's max_trajectories, default 2000).")
    seed: Annotated[int, Field(ge=0, le=2**63 - 1), BeforeValidator(_integer)] = 0
    coordinates: Annotated[list[Annotated[int, Field(ge=0), BeforeValidator(_integer)]],
                           Field(min_length=1, fail_fast=True)] | None = Field(
        None, description="The state coordinates to return (default all), e.g. the two of a plot.")


UNION_TAGS = frozenset({"matrix", "per_step", "point", "batch", "belief", "beliefs", "box", "polytope", "one",
                        "per_axis", "spec", "count", "vectors", "underapprox", "reach_set", "innovation", "tracking",
                        "ref"})
"""Union member tags pydantic puts into error locations (no field has these names); :mod:`service.errors`
strips them, and a disturbance type tag right after ``disturbance``."""


# --- responses ----------------------------------------------------------------------------------


class Policy(BaseModel):
    """`u_k = sat(offsets[k] + X_k x_0 + sum_{j<k} K_{k,j} e_j)`, `e_j = x_{j+1} - A_j x_j - B_j u_j` the
    observed innovation, `sat` clipping to a box input set (a polytope: the pull toward its Chebyshev centre)."""

    offsets: list[list[float]] = Field(description="N rows of m: d_k.")
    feedback: list[list[float]] = Field(description="(N m) x (N n): block (k, j) = K_{k,j}, zero for j >= k.")
    x0_feedback: list[list[float]] | None = Field(None, description="(N m) x n: block k = X_k, the reaction of "
                                                  "u_k to the observed initial state x_0; null (zero) for a point "
                                                  "x0, whose X_k x_0 is in the offsets.")
    saturation: Literal["clip", "radial"] = Field("clip", description="The map into the input set the bound is "
                                                  "certified with: clipping (a box) or the radial pull toward "
                                                  "`centre` (a polytope).")
    centre: list[float] | None = Field(None, description="The polytope's Chebyshev centre the radial map pulls "
                                       "toward (null for a box).")


class QueryResult(BaseModel):
    """The answer for one initial state (fields that do not apply to the method are null)."""

    x0: list[float] = Field(description="The initial state (a belief: its mean).")
    x0_cov: list[list[float]] | None = Field(None, description="A belief's covariance (null for a point).")
    candidate: int | None = Field(None, description="With `input_sequences`: the index of the candidate plan.")
    lower_bound: float | None = Field(None, description="Certified: P(reach-avoid) >= lower_bound at the "
                                      "requested confidence for the returned input_sequence (affine: the policy).")
    estimate: float | None = Field(None, description="The point estimate behind the bound.")
    std_error: float | None = None
    input_sequence: list[list[float]] | None = Field(None, description="N rows of m inputs.")
    status: str = Field(description="`optimal`, `time_limit`, `infeasible`, `checked`, ...")
    message: str | None = None
    bound_source: str | None = Field(None, description="`sampled` (RQMC certificate) or `boole` (analytic); "
                                     "affine: `joint` (tube and unsaturated-input rows, RQMC) or `saturated_mc` "
                                     "(Clopper-Pearson on simulated saturated trajectories).")
    chance_bound: float | None = Field(None, description="Boole's analytic lower bound.")
    samples: int | None = None
    iterations: int | None = None
    mc_estimate: float | None = None
    mc_std_error: float | None = None
    value: float | None = Field(None, description="DP only: the grid approximation of V*(x0), not a bound.")
    first_input: list[float] | None = Field(None, description="DP only: the DP policy at x0.")
    policy: Policy | None = Field(None, description="affine only: the policy whose saturated closed loop "
                                  "lower_bound certifies.")
    solve_s: float = 0.0


class Timing(BaseModel):
    """Seconds: waiting for a worker, shared precomputation, solving, and the whole request."""

    queue_s: float
    precompute_s: float
    solve_s: float
    total_s: float


class Cache(BaseModel):
    """Whether the per-system precomputation was already in the worker's cache."""

    hit: bool
    key: str


class DPGrid(BaseModel):
    """The grid a `dp` solve used: state axes padded beyond the tube, the input grid, the kernel."""

    lower: list[float] = Field(description="Per state axis: the first grid point (padded below the tube).")
    upper: list[float] = Field(description="Per state axis: the last grid point (padded above the tube).")
    spacing: list[float]
    counts: list[int] = Field(description="Grid points per state axis.")
    cells: int
    input_lower: list[float]
    input_upper: list[float]
    input_spacing: list[float] = Field(description="As used: both input bounds are grid inputs.")
    input_counts: list[int]
    input_points: int = Field(description="Grid inputs inside the input set.")
    disturbance_sigmas: float
    kernel: str = Field(description="`separable` (per-axis filters) or `general` (an n-D kernel).")
    memory_mb: float = Field(description="The estimated working memory of the solve.")
    value_function: dict[str, Any] | None = Field(
        None, description="With `options.return_value_function`: `axes` and `values` of V_0 on the grid "
        "(n <= 2), or on the slice over x_1, x_2 through the first x0 (`fixed` names the other coordinates).")


class UnderapproxResponse(BaseModel):
    method: str
    results: list[QueryResult]
    timing: Timing
    cache: Cache
    grid: DPGrid | None = Field(None, description="DP only: the grid actually used.")


class UnderapproxJob(UnderapproxRequest):
    """`POST /v1/jobs` body for an underapprox computation (`kind` may be omitted)."""

    kind: Literal["underapprox"] = "underapprox"


class ReachSetJob(ReachSetRequest):
    """`POST /v1/jobs` body for a reach set."""

    kind: Literal["reach_set"]


def _job_kind(value: Any) -> str:
    if isinstance(value, dict):
        return "reach_set" if value.get("kind") == "reach_set" else "underapprox"
    return "reach_set" if isinstance(value, ReachSetRequest) else "underapprox"


JobRequest = Annotated[
    Annotated[UnderapproxJob, Tag("underapprox")] | Annotated[ReachSetJob, Tag("reach_set")],
    Discriminator(_job_kind),
    Field(description='An `/v1/underapprox` body, or a `/v1/reach_sets` body with `"kind": "reach_set"`.'),
]


class ReachAnchor(BaseModel):
    """The slice's initial state with the largest certified probability (not a vertex of the hull)."""

    x0: list[float]
    lower_bound: float = Field(description="Certified at `confidence`.")
    input_sequence: list[list[float]]
    bound_source: str | None = None
    status: str


class ReachVertex(BaseModel):
    """The end of one ray: its plan succeeds with probability >= lower_bound >= threshold."""

    x0: list[float]
    direction: list[float]
    step: float = Field(description="t: x0 = anchor + t * direction.")
    lower_bound: float = Field(description="Certified at `vertex_confidence` (`boole`: exact).")
    input_sequence: list[list[float]]
    bound_source: str | None = Field(None, description="`sampled` (fresh RQMC points) or `boole` (analytic).")
    status: str = Field(description="`boundary`, `safe_set_edge`, `unbounded`, `boole_fallback` (the sampled "
                        "certificate fell short: the Boole vertex is used) or `time_limit`.")
    evaluations: int


class ReachPolytope(BaseModel):
    """The hull: `H x <= g` within `E x = f`."""

    H: list[list[float]]
    g: list[float]
    E: list[list[float]]
    f: list[float]


class ReachTiming(BaseModel):
    """Seconds: waiting, the anchor, the rays (wall clock over all workers, and their CPU time), the hull, the
    whole request."""

    queue_s: float = 0.0
    anchor_s: float = 0.0
    rays_s: float = 0.0
    rays_cpu_s: float = Field(0.0, description="CPU seconds the workers spent on the rays (over rays_s: how "
                              "many workers were busy on average).")
    hull_s: float = 0.0
    total_s: float = 0.0


class ReachSetResponse(BaseModel):
    status: str = Field(description="`ok`, `empty` (nothing reaches the threshold, or the slice misses S) or "
                        "`time_limit` (the vertices found in time: a smaller hull, still certified).")
    message: str | None = None
    method: str
    threshold: float
    confidence: float = Field(description="The whole hull holds at this confidence (union bound over vertices).")
    vertex_confidence: float
    directions: int
    anchor: ReachAnchor | None
    vertices: list[ReachVertex]
    polytope: ReachPolytope | None
    volume: float = Field(description="Measure of the hull within the slice (an area in two dimensions).")
    timing: ReachTiming


class TrajectoryTiming(BaseModel):
    """Seconds: waiting for a worker, simulating, the whole request."""

    queue_s: float
    simulate_s: float
    total_s: float


class TrajectoriesResponse(BaseModel):
    """Runs x_0..x_N restricted to `coordinates`; `safe[i]`: run i stayed in the tube (x0 in S, x_k in K_k)."""

    coordinates: list[int]
    nominal: list[list[float]] = Field(description="N + 1 states with every disturbance at its mean.")
    trajectories: list[list[list[float]]] = Field(description="samples x (N + 1) x len(coordinates).")
    safe: list[bool]
    safe_fraction: float = Field(description="The fraction of safe runs (a plain Monte Carlo estimate).")
    timing: TrajectoryTiming


class JobStatus(StrEnum):
    queued = "queued"
    running = "running"
    succeeded = "succeeded"
    failed = "failed"
    cancelled = "cancelled"
    interrupted = "interrupted"


class JobError(BaseModel):
    code: str
    message: str


class JobCreated(BaseModel):
    id: str
    status: JobStatus


class Job(BaseModel):
    """A job; `result` once it succeeded, `error` once it failed, was cancelled or interrupted."""

    id: str
    status: JobStatus
    progress: float = Field(description="Fraction of the initial states (a reach set: of its rays) done, 0..1.")
    method: str
    created_at: str
    started_at: str | None = None
    finished_at: str | None = None
    kind: Literal["underapprox", "reach_set"] = "underapprox"
    result: UnderapproxResponse | ReachSetResponse | None = None
    error: JobError | None = None


class ErrorItem(BaseModel):
    loc: list[str | int]
    field: str = Field(description="The field as a path, e.g. `system.A[0][1]`.")
    msg: str
    type: str


class ErrorResponse(BaseModel):
    """Every error response: a code, a message, the request id, and per-field details for 422."""

    code: str
    message: str
    request_id: str | None = None
    detail: list[ErrorItem] | None = None


class Health(BaseModel):
    status: str


class Ready(BaseModel):
    status: str
    workers: int
    in_flight: int
    capacity: int
    store: Literal["ok", "degraded"] = Field("ok", description="`degraded` while writes to the job store fail.")
