"""The one exception the engine raises for a problem that cannot be solved as posed."""

from __future__ import annotations

__all__ = ["InvalidProblem"]


class InvalidProblem(ValueError):
    """An invalid problem or option: ``loc`` names the field (dotted, as in the request), ``msg`` says why.

    ``loc`` is a path such as ``"system.disturbance.cov"``, ``"options.grid_spacing"``
    or ``"tube[3].H"``.  It refines ``ValueError`` (as python-control's exceptions
    refine builtins), so callers that catch ``ValueError`` keep working; the service
    turns exactly this type into a 422 and any other exception into a 500.
    """

    def __init__(self, loc: str, msg: str) -> None:
        super().__init__(f"{loc}: {msg}")
        self.loc = loc
        self.msg = msg

    def __reduce__(self) -> tuple[type[InvalidProblem], tuple[str, str]]:
        """Pickle by ``(loc, msg)``: the error crosses the process boundary from a worker."""
        return InvalidProblem, (self.loc, self.msg)

    @property
    def path(self) -> tuple[str | int, ...]:
        """``loc`` split into names and indices: ``"tube[3].H"`` -> ``("tube", 3, "H")``."""
        parts: list[str | int] = []
        for name in self.loc.replace("[", ".[").split("."):
            if name.startswith("[") and name.endswith("]") and name[1:-1].isdigit():
                parts.append(int(name[1:-1]))
            elif name:
                parts.append(name)
        return tuple(parts)

    def within(self, prefix: str) -> InvalidProblem:
        """The same error for a field nested in ``prefix`` (``"upper"`` within ``"safe_set"``)."""
        return InvalidProblem(f"{prefix}.{self.loc}" if self.loc else prefix, self.msg)
