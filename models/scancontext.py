"""ScanContext (Kim & Kim, IROS 2018), as the reference C++ code (`Scancontext.cpp`) defines it.

A scan becomes a rings x sectors matrix (20 x 60 up to 80 m): bin (ring, sector) holds the highest z of
its points after the mounting height is added (reference LIDAR_HEIGHT = 2.0 m); empty bins are 0.
Bins use the reference's ceil-based quantisation: ring = ceil(r / max_range * rings), sector =
ceil(azimuth_deg / 360 * sectors), both clamped to [1, n], azimuth = atan2(y, x) in [0, 360).

- Ring key (mean of each ring) is rotation invariant; L2-normalised it is the FAISS vector.
- Sector key (mean of each sector) gives a fast initial column shift.
- The distance is 1 - mean column cosine similarity over columns non-empty in both matrices, minimised
  over the shifts within +-round(0.5 * search_ratio * sectors) (= 3) of the sector-key shift.

Yaw convention: a best shift s means query[:, k] ~ candidate[:, k - s], so a feature at query azimuth a
sits at candidate azimuth a - s * 360 / sectors. The reported yaw is that rotation:
candidate_R_query = Rz(yaw), yaw = -s * 2 pi / sectors wrapped to [-pi, pi). Rotating the query's points by
Rz(yaw) aligns them with the candidate's. (The reference reports s * sector angle, i.e. -yaw.)

A sensor that sees only ahead (`fov_deg` < 360, e.g. 70.4 for a Livox Avia) gets its sectors across its field
of view instead of all around (sector = floor((azimuth + fov / 2) / fov * sectors), azimuth in (-180, 180],
points outside dropped), so that all of them hold points: on a 360-degree grid a Livox fills 12 of 60. The
shifts are then not circular: every shift of up to half the field of view is tried, a column shifted out of
view is empty, and the distance is 1 - the sum of column cosines over the query's non-empty columns, so
that a view seen only in part scores as far as the part it misses. With 360 nothing changes, and the option
is left out of the config (the identity of databases built before it stays the same).
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from pydantic import Field, model_validator

from lidarplace.config import Config
from lidarplace.models.encoder import (
    Description,
    Encoder,
    EncoderError,
    Reranked,
    check_points,
    l2_normalise,
    wrap_angle,
)


class ScanContextConfig(Config):
    """ScanContext's options (the reference's values by default)."""

    error: ClassVar[type[Exception]] = EncoderError
    unknown: ClassVar[str] = ("bad options for encoder 'scancontext': unknown option(s) {keys}; expected some of "
                              "{fields}")

    rings: int = Field(20, description="rings of the matrix, over max_range")
    sectors: int = Field(60, description="azimuth sectors of the matrix (across the field of view)")
    max_range: float = Field(80.0, description="metres: farther points are left out")
    mounting_height: float = Field(2.0, description="metres added to every z (the reference's LIDAR_HEIGHT)")
    search_ratio: float = Field(0.1, description="share of the sectors searched around the sector-key shift, in "
                                                 "[0, 1]")
    fov_deg: float = Field(360.0, description="degrees of azimuth the sensor sees ahead (+x), e.g. 70.4 for a Livox "
                                              "Avia; left out of the config (and its hash) at 360")

    @model_validator(mode="after")
    def _check(self) -> ScanContextConfig:
        if self.rings < 1 or self.sectors < 1:
            raise EncoderError(f"rings and sectors must be positive integers, got {self.rings} and {self.sectors}")
        if not self.max_range > 0:
            raise EncoderError(f"max_range must be positive metres, got {self.max_range}")
        if not 0 <= self.search_ratio <= 1:
            raise EncoderError(f"search_ratio must be in [0, 1], got {self.search_ratio}")
        if not 0 < self.fov_deg <= 360:
            raise EncoderError(f"fov_deg must be in (0, 360] degrees of azimuth, got {self.fov_deg}")
        return self


class ScanContext(Encoder):
    name = "scancontext"
    version = "1"

    def __init__(self, **options: Any):
        """`options`: fields of `ScanContextConfig`."""
        options = ScanContextConfig(**options)
        super().__init__(options.model_dump(exclude={"fov_deg"} if options.fov_deg >= 360 else set()))
        self.fov_deg = options.fov_deg
        self.rings = options.rings
        self.sectors = options.sectors
        self.max_range = options.max_range
        self.mounting_height = options.mounting_height
        self.search_radius = int(round(0.5 * options.search_ratio * self.sectors))
        # _shift_columns[s, k] = k - s (mod sectors): matrix[..., _shift_columns[s]] is the matrix shifted by s
        columns = np.arange(self.sectors)
        self._shift_columns = (columns[None, :] - columns[:, None]) % self.sectors

    @property
    def dim(self) -> int:
        return self.rings

    @property
    def reranks(self) -> bool:
        return True

    def context(self, points: np.ndarray) -> np.ndarray:
        """The rings x sectors float32 matrix of one scan."""
        xyz = check_points(points)  # float32, as the reference computes
        distance = np.hypot(xyz[:, 0], xyz[:, 1])
        keep = distance <= self.max_range
        xyz, distance = xyz[keep], distance[keep]
        azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
        if self.fov_deg < 360:
            keep = np.abs(azimuth) <= self.fov_deg / 2
            xyz, distance = xyz[keep], distance[keep]
            sector = np.clip(np.floor((azimuth[keep] / self.fov_deg + 0.5) * self.sectors), 0,
                             self.sectors - 1).astype(np.int64)
        else:
            sector = np.clip(np.ceil(azimuth % 360.0 / 360.0 * self.sectors), 1, self.sectors).astype(np.int64) - 1
        ring = np.clip(np.ceil(distance / self.max_range * self.rings), 1, self.rings).astype(np.int64) - 1
        bins = np.full(self.rings * self.sectors, -np.inf, dtype=np.float32)
        np.maximum.at(bins, ring * self.sectors + sector, xyz[:, 2] + self.mounting_height)
        bins[np.isneginf(bins)] = 0.0
        return bins.reshape(self.rings, self.sectors).astype(np.float32)

    def describe(self, points: np.ndarray) -> Description:
        context = self.context(points)
        if not np.any(context):
            raise EncoderError(f"the scan has no points within {self.max_range} m: its ScanContext is empty")
        return Description(vector=l2_normalise(context.mean(axis=1)), payload=context)

    def _check_contexts(self, contexts: np.ndarray, what: str) -> np.ndarray:
        contexts = np.asarray(contexts, dtype=np.float64)
        if contexts.shape[-2:] != (self.rings, self.sectors):
            raise EncoderError(
                f"{what}: expected ScanContext matrices of shape ({self.rings}, {self.sectors}), "
                f"got shape {contexts.shape}"
            )
        return contexts

    def rerank(self, query_payload: np.ndarray, candidate_payloads: np.ndarray) -> Reranked:
        query = self._check_contexts(query_payload, "query")
        candidates = self._check_contexts(candidate_payloads, "candidates")
        if query.ndim != 2 or candidates.ndim != 3:
            raise EncoderError(
                f"expected one query matrix and a stack of candidate matrices, "
                f"got shapes {query.shape} and {candidates.shape}"
            )
        if self.fov_deg < 360:
            return self._rerank_in_view(query, candidates)
        # fast shift from sector keys: the shift of each candidate's key closest (L2) to the query's
        query_key = query.mean(axis=0)
        shifted_keys = candidates.mean(axis=1)[:, self._shift_columns]  # (C, shifts, sectors)
        initial = np.linalg.norm(shifted_keys - query_key, axis=2).argmin(axis=1)  # (C,)

        window = np.arange(-self.search_radius, self.search_radius + 1)
        shifts = (initial[:, None] + window[None, :]) % self.sectors  # (C, W)
        rows = np.arange(len(candidates))
        columns = self._shift_columns[shifts][:, None, :, :]  # (C, 1, W, sectors)
        shifted = candidates[rows[:, None, None, None], np.arange(self.rings)[None, :, None, None], columns]
        dots = np.einsum("rk,crwk->cwk", query, shifted)
        norms = np.linalg.norm(query, axis=0)[None, None, :] * np.linalg.norm(shifted, axis=1)
        valid = norms > 0
        similarity = np.where(valid, dots / np.where(valid, norms, 1.0), 0.0).sum(axis=2)
        counted = valid.sum(axis=2)
        # no column non-empty in both: nothing in common (the reference divides by zero here)
        distance = np.where(counted > 0, 1.0 - similarity / np.maximum(counted, 1), 1.0)  # (C, W)
        best = distance.argmin(axis=1)
        best_shift = shifts[rows, best]
        yaw = wrap_angle(-best_shift * 2.0 * np.pi / self.sectors)
        return Reranked(distances=distance[rows, best], yaws=yaw)

    def _rerank_in_view(self, query: np.ndarray, candidates: np.ndarray) -> Reranked:
        """`rerank` for a field of view short of 360 degrees: every shift up to half of it, not circular."""
        shifts = np.arange(-(self.sectors // 2), self.sectors // 2 + 1)
        columns = np.arange(self.sectors)[None, :] - shifts[:, None]  # (W, sectors): candidate column k - s
        inside = (columns >= 0) & (columns < self.sectors)
        shifted = candidates[:, :, np.clip(columns, 0, self.sectors - 1)] * inside  # (C, rings, W, sectors)
        dots = np.einsum("rk,crwk->cwk", query, shifted)
        query_norms = np.linalg.norm(query, axis=0)
        norms = query_norms[None, None, :] * np.linalg.norm(shifted, axis=1)
        valid = norms > 0
        similarity = np.where(valid, dots / np.where(valid, norms, 1.0), 0.0).sum(axis=2)
        distance = 1.0 - similarity / max(int((query_norms > 0).sum()), 1)  # (C, W)
        best = distance.argmin(axis=1)
        rows = np.arange(len(candidates))
        yaw = wrap_angle(-shifts[best] * np.radians(self.fov_deg) / self.sectors)
        return Reranked(distances=distance[rows, best], yaws=yaw)
