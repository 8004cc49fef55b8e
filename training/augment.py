"""Augmentation of prepared clouds (after PELoc's SSDA): random yaw, translation jitter, point dropout, flips."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from lidarplace.config import Config


class Augmentation(Config):
    """How `lidarplace train` moves and thins each prepared cloud (the config's `augmentation`)."""

    yaw: bool = Field(True, description="a uniform yaw in [-pi, pi)")
    translation: float = Field(1.0, description="metres, uniform in [-t, t] on x and y")
    jitter: float = Field(0.02, description="metres, Gaussian per point")
    dropout: float = Field(0.1, description="fraction of points dropped (at most)")
    flip: float = Field(0.25, description="probability of mirroring y -> -y (and of x -> -x, independently)")

    def __call__(self, cloud: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        points = cloud[:, :3].astype(np.float32, copy=True)
        if self.dropout > 0 and len(points) > 16:
            keep = rng.random(len(points)) >= rng.uniform(0, self.dropout)
            points = points[keep] if keep.sum() >= 16 else points
        if self.yaw:
            angle = rng.uniform(-np.pi, np.pi)
            c, s = np.cos(angle), np.sin(angle)
            points[:, :2] = points[:, :2] @ np.array([[c, s], [-s, c]], dtype=np.float32)
        for axis in (0, 1):
            if rng.random() < self.flip:
                points[:, axis] = -points[:, axis]
        if self.translation > 0:
            points[:, :2] += rng.uniform(-self.translation, self.translation, 2).astype(np.float32)
        if self.jitter > 0:
            points += rng.normal(0, self.jitter, points.shape).astype(np.float32)
        return points
