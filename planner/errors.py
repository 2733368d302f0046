"""The planner's one refusal: a bad constructor argument or a tensor of the wrong shape."""
from __future__ import annotations

from schemas.errors import RealadError


class PlannerError(RealadError, ValueError):
    """A planner module refused its configuration or its input; the message names which, in one line."""


__all__ = ["PlannerError"]
