"""What both map-free pose models share: their errors (and, as they move here, the pose normalisation, the
confidence model and the rigid fit)."""

from __future__ import annotations


class PoseModelError(ValueError):
    """A pose model that cannot answer: a bad checkpoint, configuration or input; the message says what was
    expected."""


class WindowError(PoseModelError):
    """A window of earlier scans (their count, odometry or times) that the query or the pose model cannot take."""
