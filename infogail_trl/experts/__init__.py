"""Scripted multi-mode experts; their mode labels are kept for evaluation only."""

from infogail_trl.experts.circles import (
    DEFAULT_CIRCLE_MODES,
    CircleMode,
    CirclesExpert,
    collect_circles_demos,
)

__all__ = ["DEFAULT_CIRCLE_MODES", "CircleMode", "CirclesExpert", "collect_circles_demos"]
