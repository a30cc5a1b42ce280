"""The one exception the engine raises for a problem that cannot be solved as posed."""

from __future__ import annotations

__all__ = ["InvalidProblem"]


class InvalidProblem(ValueError):
    """An invalid problem or option: ``loc`` names the field (dotted, as in the request), ``msg`` says why.

    It refines ``ValueError`` (as python-control's exceptions refine builtins), so
    callers that catch ``ValueError`` keep working; the service turns exactly this
    type into a 422 and any other exception into a 500.
    """

    def __init__(self, loc: str, msg: str) -> None:
        super().__init__(f"{loc}: {msg}")
        self.loc = loc
        self.msg = msg
