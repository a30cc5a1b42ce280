"""A method as one registered object: what it reads, what it supports, what it costs, how it solves.

Each module of :mod:`worker.engine.methods` declares one :class:`Method` and
:func:`register` s it; the package imports every module it holds, so adding a method is
adding one file.  The front door (:mod:`worker.engine.solve`), the service's request
models, validation and batch split, and the docs' tables are all read from here.

Declarations are light (no scipy, no compiled kernels): the numerics live in
:mod:`worker.engine.solvers` and are imported when a method first solves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, fields
from typing import Any, Protocol

from ..model.belief import InitialState
from ..model.disturbances import DISTURBANCES
from ..model.errors import InvalidProblem
from ..model.options import CONSTRAINTS, SERVER_OPTIONS, Options
from ..model.problem import GridInfo, Problem, QueryResult
from ..support.batch import Plans
from ..support.sizes import JSON_NUMBER_BYTES, RESULT_FIXED_BYTES, Need

__all__ = ["DEFAULT", "REGISTRY", "Count", "Method", "Solved", "check_options", "describe", "get", "names",
           "option_errors", "readers", "register", "result_bytes"]

Progress = Callable[[float], None]


@dataclass
class Solved:
    """What a method's ``solve`` returns: one result per initial state, whether the per-problem work was
    cached, the seconds spent building it, and (DP) the grid used."""

    results: list[QueryResult]
    cache_hit: bool
    precompute_s: float
    grid: GridInfo | None = None


@dataclass(frozen=True)
class Count:
    """A count a request asks for (``value``, e.g. grid cells) that the server bounds by its setting ``limit``."""

    loc: str
    what: str
    value: int
    limit: str


Solve = Callable[[Problem, list[InitialState], Options, Plans, Any, "Progress | None"], Solved]
"""``solve(problem, x0s, options, given plans, given policy, progress)``."""
class Sizes(Protocol):
    """``(problem, options, batch, beliefs) -> [Need]``: bytes a solve of ``batch`` initial states asks for
    (``beliefs``: some of them are Gaussian beliefs)."""

    def __call__(self, problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]: ...


def result_bytes(problem: Problem, batch: int, beliefs: bool = False) -> list[Need]:
    """The results as JSON: per initial state its scalars, an input sequence of horizon x m numbers, and a
    belief's covariance."""
    per = RESULT_FIXED_BYTES + JSON_NUMBER_BYTES * (problem.n * (1 + problem.n * beliefs) + problem.horizon * problem.m)
    return [Need("x0", "the results (one input sequence of horizon x m numbers per initial state)", batch * per)]


def _no_counts(problem: Problem, options: Options) -> list[Count]:
    return []


def _results_only(problem: Problem, options: Options, batch: int, beliefs: bool = False) -> list[Need]:
    return result_bytes(problem, batch, beliefs)


def _time_limit(problem: Problem, options: Options, batch: int) -> float:
    return options.time_limit_s


@dataclass(frozen=True)
class Method:
    """One solution method, declared once.

    ``options``: the :class:`Options` fields it reads (any other given one is an error);
    ``disturbances``: the disturbance types it supports (None: every type);
    ``computes``: ``"input_sequence"`` (an open-loop plan; a given ``input_sequence`` is
    certified instead) or ``"policy"`` (no input sequence may be given);
    ``splittable``: a batch of initial states may be split across workers (no shared solve);
    ``analytic``: the bound is exact (no sampling, so no confidence);
    ``beliefs``: an initial state may be a Gaussian belief ``{mean, cov}``;
    ``given_policy``: a closed-loop policy may be given to certify instead of optimizing one;
    ``bounded_sets``: the sets must be bounded (validation checks their bounding boxes, 4 n LPs each);
    ``reach_options``: what a reach set built on it reads (None: no reach sets);
    ``solve(problem, x0s, options, plans, policy, progress) -> Solved``;
    ``memory`` / ``result_size`` ``(problem, options, batch) -> [Need]``: bytes of working memory and of
    the response; ``seconds(problem, options, batch)``: how long it may run (it stops itself then);
    ``cost(problem, options, batch)``: how long it is predicted to run (its lane: the service's scheduler);
    ``counts(problem, options) -> [Count]``: its own checks before solving (InvalidProblem) and the
    counts the server bounds.
    """

    name: str
    summary: str
    options: frozenset[str]
    solve: Solve
    memory: Sizes
    disturbances: frozenset[str] | None = None
    computes: str = "input_sequence"
    splittable: bool = True
    analytic: bool = False
    beliefs: bool = False
    given_policy: bool = False
    bounded_sets: bool = False
    reach_options: frozenset[str] | None = None
    result_size: Sizes = _results_only
    seconds: Callable[[Problem, Options, int], float] = _time_limit
    cost: Callable[[Problem, Options, int], float] = _time_limit
    counts: Callable[[Problem, Options], list[Count]] = _no_counts
    order: int = field(default=100, compare=False)   # position in listings (the default method first)

    def supports(self, kind: str) -> bool:
        """Whether it takes a disturbance of type ``kind``."""
        return self.disturbances is None or kind in self.disturbances

    def disturbance_error(self, kind: str) -> str | None:
        """Why this method cannot take a disturbance of type ``kind`` (None if it can)."""
        if self.disturbances is None or kind in self.disturbances:
            return None
        takers = " or ".join(m.name for m in REGISTRY.values() if m.supports(kind))
        wanted = " or ".join(DISTURBANCES[k].__name__ for k in sorted(self.disturbances))
        return f"{self.name!r} needs a {wanted} disturbance, got {kind!r}; use {takers}"

    def input_sequence_error(self) -> str | None:
        """Why no input sequence may be given (None if one may)."""
        if self.computes == "input_sequence":
            return None
        takers = " and ".join(m.name for m in REGISTRY.values() if m.computes == "input_sequence")
        return f"only for methods {takers} ({self.name} computes a {self.computes})"


    def policy_error(self) -> str | None:
        """Why no policy may be given (None if one may)."""
        if self.given_policy:
            return None
        takers = " and ".join(m.name for m in REGISTRY.values() if m.given_policy)
        return f"only for method {takers} (a closed-loop policy to certify)"

    def belief_error(self) -> str | None:
        """Why no initial state may be a belief (None if one may)."""
        if self.beliefs:
            return None
        takers = [m.name for m in REGISTRY.values() if m.beliefs]
        listed = " and ".join([", ".join(takers[:-1]), takers[-1]] if len(takers) > 1 else takers)
        return f"method {self.name} takes point initial states; a belief ({{mean, cov}}) is for methods {listed}"


REGISTRY: dict[str, Method] = {}
"""The methods by name, the default one first."""

DEFAULT = "ftbu"
"""The method of a request that names none."""


def register(method: Method) -> Method:
    """Add ``method`` to the registry (a name is registered once)."""
    if method.name in REGISTRY:
        raise ValueError(f"method {method.name!r} is registered twice")
    unknown = method.options - {f.name for f in fields(Options)}
    if unknown:
        raise ValueError(f"method {method.name!r} reads unknown options {sorted(unknown)}")
    REGISTRY[method.name] = method
    ordered = sorted(REGISTRY.values(), key=lambda m: (m.name != DEFAULT, m.order, m.name))
    REGISTRY.clear()
    REGISTRY.update((m.name, m) for m in ordered)
    return method


def names() -> tuple[str, ...]:
    """The registered method names, the default first."""
    return tuple(REGISTRY)


def get(name: str) -> Method:
    """The method called ``name``; :class:`InvalidProblem` (``method``) for an unknown one."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise InvalidProblem("method", f"must be one of {', '.join(REGISTRY)}, got {name!r}") from None


def readers(option: str) -> list[str]:
    """The methods that read ``option``."""
    return [m.name for m in REGISTRY.values() if option in m.options]


def option_errors(options: Options, reads: Iterable[str], what: str,
                  given: Iterable[str] | None = None) -> list[InvalidProblem]:
    """Every fault of ``options`` for ``what`` (e.g. ``"method 'dp'"``), each naming ``options.<name>``:
    a value out of its bounds, or an option set that ``what`` does not read.

    ``given``: the names the caller set (the service knows them); by default those that differ
    from their defaults.  An option a method does not read is an error, not silently ignored
    (python-control's convention for keywords).
    """
    out = []
    for f in fields(Options):
        why = CONSTRAINTS[f.name].error(getattr(options, f.name))
        if why is not None:
            out.append(InvalidProblem(f"options.{f.name}", why))
    if not out and options.min_points > options.max_points:
        out.append(InvalidProblem("options.min_points", f"must not exceed max_points = {options.max_points}"))
    if given is None:
        default = Options()
        given = [f.name for f in fields(Options) if getattr(options, f.name) != getattr(default, f.name)]
    for name in sorted(set(given) - set(reads) - SERVER_OPTIONS):
        out.append(InvalidProblem(f"options.{name}", f"does not apply to {what} (it is read by "
                                  f"{', '.join(readers(name)) or 'no method'})"))
    return out


def check_options(options: Options, reads: Iterable[str], what: str, given: Iterable[str] | None = None) -> None:
    """:func:`option_errors`' first fault raised, if any."""
    errors = option_errors(options, reads, what, given)
    if errors:
        raise errors[0]


def describe(method: Method) -> dict[str, Any]:
    """The method's facts as a row of the docs' tables."""
    return {"name": method.name, "summary": method.summary, "options": sorted(method.options),
            "disturbances": "all" if method.disturbances is None else sorted(method.disturbances),
            "computes": method.computes, "splittable": method.splittable,
            "reach_sets": method.reach_options is not None}
