"""Scene-coordinate pose regression: the map-free pose path of PELoc ("Unleashing the Power of Data Generation
in One-Pass Outdoor LiDAR Localization", section 3.4), on a polar bird's-eye view so that it trains on two CPU cores.

A network predicts, for every occupied cell of the scan's polar BEV grid, where in the world the points of that
cell are; the pose follows from those correspondences (sensor-frame cell centroid -> predicted world point) by
RANSAC over two-cell hypotheses of (x, y, yaw) and least-squares rigid fits (Kabsch) of the inliers. Nothing of
the map is needed at query time: the map is in the weights.

- Input: per polar cell (`rings` rings of `ring_m` metres x `sectors` sectors), log(1 + points / 16) and the
  highest, lowest and mean z of its points, divided by 4 m; points within `inner_m` of the sensor are left out
  (a spinning sensor's own rings of ground returns, which a training view moved sideways carries off-centre).
- Cell features: a CNN whose 3x3 convolutions wrap around the azimuth (dilations widening the context), plus a
  learnt embedding of the ring. A yaw of whole sectors rolls the features with the scan, so a cell's features,
  and so its predicted world position, do not depend on the heading: a road driven the other way needs no
  training of its own.
- `grid="cartesian"` (an option) replaces the polar cells by squares of `cell_m` over +-`rings * ring_m`, with
  zero padding and no ring embedding: a wall looks the same from 4 m and from 12 m, so what the training drive
  saw of the street's far side carries over to a scan taken in the other lane; the heading is then learnt from
  the views' random yaws.
- Place token: the scan's descriptor from the frozen bundled place encoder (`bspr`, rotation-invariant), through
  a small MLP, joined to every cell's features. It says roughly where the scan is, so the cells only have to say
  where in that place they are; trained from scratch without it the network stayed at tens of metres
  (docs/experiments/2026-12-16-scene-coordinates.md).
- Head: an MLP per cell classifies the world cell (`class_m` metres square, one class per cell of the map that
  training points fall into) and regresses the offset from that cell's centre and the height (hierarchical
  scene-coordinate classification, as HSCNet does for images: classes let an ambiguous cell keep two answers
  apart instead of averaging them).
- Loss (PELoc eq. 7 on the regressed part): cross-entropy of the world cell plus `offset_weight` times the L1
  of the offset (in cells) and height (in 10 m); optionally PELoc's KP-CL on the cell features
  (`key_point_contrastive_loss`, through the `contrastive_dim` projection).
- Window (`ScanWindow`, `predict_window`; the temporal constraint of STCLoc, "Deep LiDAR Localization With
  Spatio-Temporal Constraints"): the newest scan's pose from one RANSAC over the correspondences of several scans
  of the drive, brought into its frame by their odometry.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from safetensors.torch import load as load_tensors
from torch import nn

from lidarplace.config import Config
from lidarplace.models.pose_common import (
    ConfidenceModel,
    PoseModelError,
    PoseNormalisation,
    WindowError,
    place_descriptors,
    place_encoder,
    rigid_fit,
)
from lidarplace.scans.projections import polar_cells
from lidarplace.scans.sensor_inference import scan_mismatch
from lidarplace.scans.sensors import get_sensor

INNER_M = 6.0
WEIGHTS, META = "model.safetensors", "scr.json"  # a checkpoint folder (`training.scene_coordinates` writes it)
FORMAT = "lidarplace-scr/1"


class ScrConfig(Config):
    """The scene-coordinate model's grid, network and RANSAC (`lidarplace config show train-pose-scr`, under
    `model`)."""

    error: ClassVar[type[Exception]] = PoseModelError

    sensor: str = Field("hdl64", description="sensor profile of the scans")
    rings: int = Field(24, description="rings of the polar grid (24 of 2 m: 48 m around the sensor)")
    ring_m: float = Field(2.0, description="metres per ring")
    sectors: int = Field(96, description="azimuth sectors of the polar grid")
    grid: str = Field("polar", description="polar, or cartesian: square cells of cell_m over +-rings * ring_m "
                                           "(no rings, no sectors)")
    cell_m: float = Field(1.25, description="metres per cell of a cartesian grid")
    z_range: tuple[float, float] = Field((-4.0, 12.0), description="metres in the sensor frame; points outside are "
                                                                   "left out")
    inner_m: float | None = Field(None, description="points nearer than this (m) in the plane are left out; none: "
                                                    f"{INNER_M} for a spinning sensor (its own rings of ground "
                                                    "returns), 0 for others")
    width: int = Field(48, description="channels of the cell CNN")
    dilations: tuple[int, ...] = Field((1, 1, 2, 4, 8, 1), description="dilation of each 3x3 convolution")
    hidden: int = Field(256, description="hidden width of the cell head")
    place_encoder: str = Field("bspr", description="frozen bundled encoder whose descriptor is the place token; "
                                                   "empty: none")
    place_dim: int = Field(256, description="length of the place encoder's descriptor")
    place_width: int = Field(128, description="width of the place token's MLP")
    class_m: float = Field(8.0, description="metres: side of a world cell, one class each")
    classes: int = Field(0, description="world cells the head classifies; set from the map at training")
    min_points: int = Field(2, description="a cell with fewer points gives no correspondence")
    inlier_m: float = Field(1.5, description="metres: RANSAC's inlier distance")
    hypotheses: int = Field(512, description="RANSAC hypotheses")
    candidates: int = Field(3, description="world points per cell offered to RANSAC: the likeliest classes'")
    contrastive_dim: int = Field(0, description="> 0: a projection of the cell features for KP-CL (training only)")

    @model_validator(mode="before")
    @classmethod
    def _inner(cls, values: Any) -> Any:
        if isinstance(values, dict) and values.get("inner_m") is None:
            profile = get_sensor(values.get("sensor", cls.model_fields["sensor"].default))
            values = {**values, "inner_m": INNER_M if profile.pattern == "spinning" else 0.0}
        return values

    @model_validator(mode="after")
    def _check(self) -> ScrConfig:
        get_sensor(self.sensor)
        if self.rings <= 0 or self.sectors <= 0 or not self.ring_m > 0 or not self.class_m > 0:
            raise PoseModelError("rings, sectors, ring_m and class_m must be positive")
        if self.grid not in ("polar", "cartesian") or not self.cell_m > 0:
            raise PoseModelError(f"grid must be 'polar' or 'cartesian' and cell_m positive, got {self.grid!r}, "
                                 f"{self.cell_m}")
        if self.inner_m < 0:
            raise PoseModelError(f"inner_m must be at least 0, got {self.inner_m}")
        if self.place_encoder and self.place_dim <= 0:
            raise PoseModelError("a place encoder needs place_dim > 0")
        return self

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of the grid: (rings, sectors), or the square of cells for a cartesian grid."""
        if self.grid == "polar":
            return self.rings, self.sectors
        side = int(np.ceil(2 * self.rings * self.ring_m / self.cell_m))
        return side, side

    def as_dict(self) -> dict:
        return self.model_dump(mode="json")

    @classmethod
    def from_dict(cls, values: dict) -> ScrConfig:
        return cls.model_validate(values)


def grid_cells(points: np.ndarray, config: ScrConfig) -> np.ndarray:
    """The cell (row * columns + column) of every point, -1 outside the grid, the height range or within
    `inner_m` of the sensor."""
    reach = config.rings * config.ring_m
    if config.grid == "polar":
        cells = polar_cells(points, config.rings, config.sectors, reach)
    else:
        side = config.shape[0]
        index = np.floor((points[:, :2].astype(np.float64) + reach) / config.cell_m).astype(np.int64)
        cells = np.where(((index >= 0) & (index < side)).all(axis=1), index[:, 0] * side + index[:, 1], -1)
    inside = (points[:, 2] > config.z_range[0]) & (points[:, 2] < config.z_range[1])
    if config.inner_m:
        inside &= np.hypot(points[:, 0], points[:, 1]) >= config.inner_m
    return np.where(inside, cells, -1)


def grid_input(points: np.ndarray, cells: np.ndarray, config: ScrConfig) -> np.ndarray:
    """(4, rows, columns) float32: log(1 + count / 16), highest, lowest and mean z / 4 m (0 where empty)."""
    size = int(np.prod(config.shape))
    inside = cells >= 0
    cell, z = cells[inside], points[inside, 2].astype(np.float64)
    count = np.bincount(cell, minlength=size)
    highest = np.full(size, -np.inf)
    np.maximum.at(highest, cell, z)
    lowest = np.full(size, np.inf)
    np.minimum.at(lowest, cell, z)
    occupied = count > 0
    mean = np.bincount(cell, weights=z, minlength=size) / np.maximum(count, 1)
    image = np.stack([np.log1p(count / 16.0), np.where(occupied, highest, 0.0) / 4.0,
                      np.where(occupied, lowest, 0.0) / 4.0, np.where(occupied, mean, 0.0) / 4.0])
    return image.reshape(4, *config.shape).astype(np.float32)


def cell_centroids(points: np.ndarray, cells: np.ndarray, config: ScrConfig) -> tuple[np.ndarray, np.ndarray]:
    """(cells, 3) mean of the points of every cell and (cells,) their counts."""
    size = int(np.prod(config.shape))
    inside = cells >= 0
    cell = cells[inside]
    count = np.bincount(cell, minlength=size)
    sums = np.stack([np.bincount(cell, weights=points[inside, k], minlength=size) for k in range(3)], axis=1)
    return sums / np.maximum(count, 1)[:, None], count


@dataclass(frozen=True)
class WorldCells:
    """The classes: squares of `size` metres of the world plane that training points fell into."""

    origin: tuple  # world (x, y) of the corner of square (0, 0)
    size: float
    columns: int
    keys: tuple  # row * columns + column of each class, ascending

    @classmethod
    def of(cls, world_xy: np.ndarray, size: float) -> WorldCells:
        origin = world_xy.min(axis=0) - size
        index = np.floor((world_xy - origin) / size).astype(np.int64)
        columns = int(index[:, 1].max()) + 2
        keys = np.unique(index[:, 0] * columns + index[:, 1])
        return cls(tuple(float(v) for v in origin), float(size), columns, tuple(int(k) for k in keys))

    @functools.cached_property
    def centres(self) -> np.ndarray:
        keys = np.asarray(self.keys)
        return np.column_stack([keys // self.columns + 0.5, keys % self.columns + 0.5]) * self.size + self.origin

    def labels(self, world_xy: np.ndarray) -> np.ndarray:
        """The class of each (..., 2) world point, -1 where no training point fell."""
        index = np.floor((world_xy - np.asarray(self.origin)) / self.size).astype(np.int64)
        key = index[..., 0] * self.columns + index[..., 1]
        keys = np.asarray(self.keys)
        position = np.clip(np.searchsorted(keys, key), 0, len(keys) - 1)
        valid = (index[..., 1] >= 0) & (index[..., 1] < self.columns) & (keys[position] == key)
        return np.where(valid, position, -1)


class GridConv(nn.Module):
    """3x3 convolution over (ring, sector) features: circular padding along sectors, zeros along rings (zeros
    along both axes of a cartesian grid)."""

    def __init__(self, in_channels: int, out_channels: int, dilation: int = 1, circular: bool = True):
        super().__init__()
        self.dilation, self.circular = dilation, circular
        self.conv = nn.Conv2d(in_channels, out_channels, 3, dilation=dilation, bias=False)
        self.norm = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        d = self.dilation
        x = F.pad(F.pad(x, (d, d, 0, 0), mode="circular"), (0, 0, d, d)) if self.circular else F.pad(x, (d,) * 4)
        return F.relu(self.norm(self.conv(x)))


class SceneCoordinateNet(nn.Module):
    def __init__(self, config: ScrConfig):
        super().__init__()
        if config.classes <= 0:
            raise PoseModelError("a scene-coordinate network needs its map's classes (config.classes > 0)")
        self.config = config
        width = config.width
        polar = config.grid == "polar"
        self.cnn = nn.Sequential(*(GridConv(4 if i == 0 else width, width, d, polar)
                                   for i, d in enumerate(config.dilations)))
        self.ring = nn.Parameter(torch.zeros(1, width, config.rings, 1)) if polar else None  # a cartesian grid
        # keeps its convolutions' translation invariance
        place = config.place_width if config.place_encoder else 0
        self.place = nn.Sequential(nn.Linear(config.place_dim, 256), nn.ReLU(), nn.Linear(256, place)) \
            if place else None
        self.head = nn.Sequential(nn.Linear(width + place, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU(),
                                  nn.Linear(config.hidden, config.hidden), nn.LayerNorm(config.hidden), nn.ReLU())
        self.classify = nn.Linear(config.hidden, config.classes)
        self.offset = nn.Linear(config.hidden, 3)
        dim = config.contrastive_dim
        self.project = nn.Sequential(nn.Linear(width, dim), nn.ReLU(), nn.Linear(dim, dim)) if dim else None

    def cell_features(self, image: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
        """(B, K, width): the CNN's features of the cells (B, K) of each grid image (PELoc's key points)."""
        features = self.cnn(image)
        features = (features if self.ring is None else features + self.ring).flatten(2)
        return torch.gather(features, 2, cells[:, None, :].expand(-1, features.shape[1], -1)).transpose(1, 2)

    def heads(self, features: torch.Tensor, place: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Class logits (B, K, classes) and offsets (B, K, 3) of cell features (B, K, width)."""
        if self.place is not None:
            token = self.place(place)[:, None, :].expand(-1, features.shape[1], -1)
            features = torch.cat([features, token], dim=2)
        hidden = self.head(features)
        return self.classify(hidden), self.offset(hidden)

    def forward(self, image: torch.Tensor, place: torch.Tensor | None, cells: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """Class logits (B, K, classes) and offsets (B, K, 3) of the cells (B, K) of each grid image."""
        return self.heads(self.cell_features(image, cells), place)


KP_CL_NOISE = 0.1  # PELoc eq. 5: the norm of the noise added to each feature vector
KP_CL_DIM = 128  # PELoc: the projected features have 128 dimensions


def key_point_contrastive_loss(net: SceneCoordinateNet, features: torch.Tensor, cells: torch.Tensor,
                               temperature: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """PELoc's KP-CL (eqs. 5-6) over the cells of each scan: two views of the features (B, K, C) with
    noise of norm 0.1 along their signs, projected and normalised; a cell's own first view is its positive, the
    other cells' first and second views its negatives (the same cell drawn twice is neither; a cell without
    negatives adds nothing)."""
    def noisy():
        noise = torch.rand(features.shape, generator=generator).to(features.device)
        return features + torch.sign(features) * noise / noise.norm(dim=-1, keepdim=True) * KP_CL_NOISE

    z, z1, z2 = (F.normalize(net.project(x), dim=-1) for x in (features, noisy(), noisy()))
    positive = (z * z1).sum(dim=-1) / temperature
    same = cells[:, :, None] == cells[:, None, :]
    negatives = torch.cat([(z @ z1.transpose(1, 2) / temperature).masked_fill(same, -torch.inf),
                           (z @ z2.transpose(1, 2) / temperature).masked_fill(same, -torch.inf)], dim=2)
    spread = torch.logsumexp(negatives, dim=2)
    counted = torch.isfinite(spread)
    return (spread - positive)[counted].sum() / counted.sum().clamp(min=1)


OFFSET_HEIGHT_M = 10.0  # the height is regressed in units of 10 m


def offset_targets(world: np.ndarray, labels: np.ndarray, classes: WorldCells) -> np.ndarray:
    """(..., 3): the offset of each world point from its class centre in class widths, and its height / 10 m."""
    centres = classes.centres[np.maximum(labels, 0)]
    return np.concatenate([(world[..., :2] - centres) / classes.size, world[..., 2:] / OFFSET_HEIGHT_M], axis=-1)


def world_candidates(logits: torch.Tensor, offsets: torch.Tensor, classes: WorldCells, candidates: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The `candidates` likeliest world points of each of one scan's K cells, from its class logits (K, classes)
    and offsets (K, 3): (K * candidates, 3) points, their cells (K * candidates,) and class probabilities."""
    probability, label = torch.softmax(logits, dim=1).topk(min(candidates, logits.shape[1]), dim=1)
    offset = offsets.cpu().numpy().astype(np.float64)
    cells = np.repeat(np.arange(len(offset)), label.shape[1])
    centres = classes.centres[label.cpu().numpy().ravel()]
    world = np.column_stack([centres + offset[cells, :2] * classes.size, offset[cells, 2] * OFFSET_HEIGHT_M])
    return world, cells, probability.cpu().numpy().ravel().astype(np.float64)


SCORED = 1024  # correspondences, drawn like the hypotheses' pairs, that score each hypothesis


def solve_pose(source: np.ndarray, target: np.ndarray, config: ScrConfig, rng: np.random.Generator,
               weights: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """world_T_sensor from (N, 3) sensor-frame points and their predicted world points, and its inlier count: the
    first of `solve_poses`."""
    return solve_poses(source, target, config, rng, weights)[0]


DISTINCT_M, DISTINCT_YAW = 4.0, np.radians(30.0)  # hypotheses closer than both to a kept pose are the same answer


def solve_poses(source: np.ndarray, target: np.ndarray, config: ScrConfig, rng: np.random.Generator,
                weights: np.ndarray | None = None, keep: int = 1) -> list[tuple[np.ndarray, int]]:
    """Up to `keep` distinct world_T_sensor hypotheses (best first) from (N, 3) sensor-frame points and their
    predicted world points, each with its inlier count: the (x, y, yaw) of two correspondences, drawn `hypotheses`
    times (in proportion to `weights`, where given), is scored by how many of `SCORED` correspondences it brings
    within `inlier_m` in the plane; all correspondences within `inlier_m` of the best one are fitted rigidly in
    3-D, twice. The next answer is the best-scored hypothesis at least DISTINCT_M or DISTINCT_YAW from every one
    kept (e.g. the pose turned by 180 degrees on a road that looks alike both ways)."""
    count = len(source)
    if count < 3:
        return [(np.eye(4), 0)]
    # a probability that underflowed to 0 would leave too few correspondences to draw the referees from
    chance = None if weights is None else (weights + 1e-9) / (weights + 1e-9).sum()
    pairs = rng.choice(count, size=(config.hypotheses, 2), p=chance)
    a, b = source[pairs[:, 0], :2], source[pairs[:, 1], :2]
    world_a, world_b = target[pairs[:, 0], :2], target[pairs[:, 1], :2]
    yaw = (np.arctan2(*(world_b - world_a).T[::-1]) - np.arctan2(*(b - a).T[::-1]))
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    shift = world_a - np.column_stack([cos[:, 0] * a[:, 0] - sin[:, 0] * a[:, 1],
                                       sin[:, 0] * a[:, 0] + cos[:, 0] * a[:, 1]])

    def squared_misses(hypotheses, points):
        """(H, P) squared planar distances between the moved sensor-frame points and their world points."""
        x, y = source[None, points, 0], source[None, points, 1]
        return ((cos[hypotheses] * x - sin[hypotheses] * y + shift[hypotheses, :1] - target[None, points, 0]) ** 2
                + (sin[hypotheses] * x + cos[hypotheses] * y + shift[hypotheses, 1:] - target[None, points, 1]) ** 2)

    scored = rng.choice(count, size=min(count, SCORED), replace=False, p=chance)
    scores = (squared_misses(slice(None), scored) < config.inlier_m ** 2).sum(axis=1)
    open_ = np.ones(len(scores), bool)
    found = []
    while len(found) < keep and open_.any():
        best = int(np.flatnonzero(open_)[scores[open_].argmax()])
        found.append(_refined(source, target, squared_misses([best], slice(None))[0] < config.inlier_m ** 2,
                              config.inlier_m))
        pose = found[-1][0]
        turn = np.abs((yaw - np.arctan2(pose[1, 0], pose[0, 0]) + np.pi) % (2 * np.pi) - np.pi)
        open_ &= (np.linalg.norm(shift - pose[:2, 3], axis=1) >= DISTINCT_M) | (turn >= DISTINCT_YAW)
    return found


def _refined(source: np.ndarray, target: np.ndarray, chosen: np.ndarray, inlier_m: float) -> tuple[np.ndarray, int]:
    """The rigid fit of the `chosen` correspondences, refitted twice on those within `inlier_m` of it."""
    if chosen.sum() < 3:
        return np.eye(4), int(chosen.sum())
    pose = rigid_fit(source[chosen], target[chosen])
    for _ in range(2):
        refitted = np.linalg.norm(source @ pose[:3, :3].T + pose[:3, 3] - target, axis=1) < inlier_m
        if refitted.sum() < 3:
            break
        chosen, pose = refitted, rigid_fit(source[refitted], target[refitted])
    return pose, int(chosen.sum())


@dataclass
class SceneCoordinatePrediction:
    poses: np.ndarray  # (B, 4, 4) world_T_sensor
    inliers: np.ndarray  # (B,)
    cells: np.ndarray  # (B,) cells that gave a correspondence


@dataclass(frozen=True)
class ScanWindow:
    """STCLoc's temporal constraint for scene coordinates: the newest scan's pose from one RANSAC over the
    correspondences of `scans` scans of the drive, picked `spacing_m` of path apart and brought into the newest
    scan's frame by their odometry. Its own confidence model, fitted on windows of the validation session."""

    scans: int = 5
    spacing_m: float = 15.0
    confidence: ConfidenceModel = ConfidenceModel()

    def __post_init__(self):
        if self.scans < 2 or not self.spacing_m > 0:
            raise WindowError(f"a window takes at least 2 scans at a positive spacing, got {self.scans} scans "
                              f"{self.spacing_m} m apart")


def window_frames(path_m: np.ndarray, frame: int, window: ScanWindow) -> list[int]:
    """The frames of a drive that a window ending at `frame` takes, oldest first: for j = 1 .. scans - 1 the
    last frame at least j * spacing_m of path (`scans.poses.travelled`, never decreasing) before it, then `frame`;
    fewer near the drive's start."""
    targets = path_m[frame] - window.spacing_m * np.arange(window.scans - 1, 0, -1)
    earlier = np.searchsorted(path_m[:frame + 1], targets, side="right") - 1
    return [int(index) for index in earlier if index >= 0] + [frame]


def check_window_size(window: ScanWindow | None, scans: int, method: str = "scene-coordinates") -> None:
    """Refuse a window of `scans` scans where a pose model's `window` cannot take it."""
    if window is None:
        raise WindowError(f"this pose model ({method}) takes one scan: it has no window of earlier scans "
                          "(lidarplace train-pose --window)")
    if scans > window.scans:
        raise WindowError(f"a window of {scans} scans; this pose model takes at most {window.scans} (the newest "
                          f"and earlier ones about {window.spacing_m:g} m of path apart)")


def solve_window(found: list[tuple], newest_T_scans: np.ndarray, config: ScrConfig, rng: np.random.Generator
                 ) -> SceneCoordinatePrediction:
    """The newest scan's pose from the correspondences of a window's scans (`scan_correspondences` of each, oldest
    first) and their poses in its frame: one RANSAC over all of them, each scan drawn as often as the others."""
    sources, worlds, weights = [], [], []
    for (source, world, probability, _), moved in zip(found, newest_T_scans, strict=True):
        sources.append(source @ moved[:3, :3].T + moved[:3, 3])
        worlds.append(world)
        weights.append(probability / max(probability.sum(), 1e-9))
    pose, count = solve_pose(np.concatenate(sources), np.concatenate(worlds), config, rng, np.concatenate(weights))
    return SceneCoordinatePrediction(pose[None], np.asarray([count]), np.asarray([sum(f[3] for f in found)]))


@dataclass
class SceneCoordinateRegressor:
    """A trained scene-coordinate network with its classes and confidence: `predict(points) -> (world_T_query,
    confidence)`, the interface of `lidarplace.models.apr.PoseRegressor`; with a fitted `window`,
    `predict_window` takes the drive's earlier scans too."""

    net: SceneCoordinateNet
    classes: WorldCells
    normalisation: PoseNormalisation  # the map box the training poses span (for refusing another map)
    info: dict = field(default_factory=dict)
    confidence: ConfidenceModel = ConfidenceModel()  # of log(1 + inliers), log(1 + outliers); uncalibrated: the
    # inlier share
    window: ScanWindow | None = None
    method = "scene-coordinates"

    @property
    def config(self) -> ScrConfig:
        return self.net.config

    @property
    def calibrated(self) -> bool:
        return self.confidence.calibrated

    @functools.cached_property
    def place_hash(self) -> str | None:
        name = self.config.place_encoder
        return place_encoder(name).config_hash if name else None

    def scan_correspondences(self, image: np.ndarray, place: np.ndarray | None, centroids: np.ndarray,
                             counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """One prepared scan's (M, 3) sensor-frame points, their predicted (M, 3) world points and class
        probabilities, and how many cells offered them."""
        device = next(self.net.parameters()).device
        cells = np.flatnonzero(counts >= self.config.min_points)
        self.net.eval()
        with torch.no_grad():
            logits, offsets = self.net(torch.as_tensor(image[None], device=device),
                                       None if place is None else torch.as_tensor(place[None], device=device),
                                       torch.as_tensor(cells, device=device)[None])
        world, cell, probability = world_candidates(logits[0], offsets[0], self.classes, self.config.candidates)
        return np.asarray(centroids[cells][cell], np.float64), world, probability, len(cells)

    def correspondences(self, images: np.ndarray, places: np.ndarray | None, centroids: np.ndarray,
                        counts: np.ndarray, seed: int = 0) -> SceneCoordinatePrediction:
        """Poses from prepared inputs: (B, 4, R, S) grid images, (B, place_dim) descriptors, (B, R*S, 3) cell
        centroids and (B, R*S) counts."""
        rng = np.random.default_rng(seed)
        poses, inliers, used = [], [], []
        for index in range(len(images)):
            source, world, probability, cells = self.scan_correspondences(
                images[index], None if places is None else places[index], centroids[index], counts[index])
            pose, count = solve_pose(source, world, self.config, rng, probability)
            poses.append(pose)
            inliers.append(count)
            used.append(cells)
        return SceneCoordinatePrediction(np.stack(poses), np.asarray(inliers), np.asarray(used))

    def window_correspondences(self, inputs: list[tuple], places: np.ndarray | None, newest_T_scans: np.ndarray,
                               seed: int = 0) -> SceneCoordinatePrediction:
        """The newest scan's pose from the prepared inputs (`prepare_scan`) of a window's scans, oldest first, and
        each one's pose in the newest scan's frame (4x4, the last the identity): `solve_window`."""
        found = [self.scan_correspondences(image, None if places is None else places[index], centroids, counts)
                 for index, (image, centroids, counts) in enumerate(inputs)]
        return solve_window(found, newest_T_scans, self.config, np.random.default_rng(seed))

    def _prepared(self, clouds: list[np.ndarray]) -> list[tuple]:
        """Each scan's `prepare_scan` inputs; a scan its sensor profile cannot have seen is refused."""
        profile = get_sensor(self.config.sensor)
        inputs = []
        for index, cloud in enumerate(clouds):
            cloud = np.asarray(cloud)
            which = "the scan" if len(clouds) == 1 else f"scan {index + 1} of {len(clouds)}"
            if cloud.ndim != 2 or cloud.shape[1] < 3 or not len(cloud):
                raise PoseModelError(f"{which}: expected a non-empty (N, 3) cloud, got shape {cloud.shape}")
            problem = scan_mismatch(cloud[::4] if len(cloud) >= 4000 else cloud, profile)
            if problem is not None:
                raise PoseModelError(f"{which} does not look like one of the pose model's sensor "
                                     f"({self.config.sensor}): {problem}; expected scans from the sensor the "
                                     "model was trained on")
            inputs.append(prepare_scan(cloud[:, :3], self.config))
        return inputs

    def predict_batch(self, clouds: list[np.ndarray], places: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The poses and confidences of several scans; a scan its sensor profile cannot have seen is refused."""
        inputs = self._prepared(clouds)
        if places is None:
            places = place_descriptors([np.asarray(c) for c in clouds], self.config)
        prediction = self.correspondences(np.stack([i[0] for i in inputs]), places,
                                          np.stack([i[1] for i in inputs]), np.stack([i[2] for i in inputs]))
        return prediction.poses, self.pose_confidence(prediction)

    def pose_confidence(self, prediction: SceneCoordinatePrediction, model: ConfidenceModel | None = None
                        ) -> np.ndarray:
        model = self.confidence if model is None else model
        if not model.calibrated:
            return prediction.inliers / np.maximum(prediction.cells, 1)
        return model(inlier_features(prediction))

    def predict(self, points: np.ndarray, place: np.ndarray | None = None) -> tuple[np.ndarray, float]:
        poses, confidence = self.predict_batch([points], None if place is None else np.asarray(place)[None])
        return poses[0], float(confidence[0])

    def predict_hypotheses(self, points: np.ndarray, place: np.ndarray | None = None, keep: int = 3
                           ) -> list[tuple[np.ndarray, float]]:
        """Up to `keep` distinct poses of one scan with their confidences, best first (`solve_poses`); the first
        is `predict`'s."""
        (image, centroids, counts), = self._prepared([points])
        if place is None:
            places = place_descriptors([np.asarray(points)], self.config)
            place = None if places is None else places[0]
        source, world, probability, cells = self.scan_correspondences(image, place, centroids, counts)
        found = solve_poses(source, world, self.config, np.random.default_rng(0), probability, keep)
        prediction = SceneCoordinatePrediction(np.stack([pose for pose, _ in found]),
                                               np.asarray([inliers for _, inliers in found]),
                                               np.full(len(found), cells))
        return list(zip(prediction.poses, self.pose_confidence(prediction).tolist(), strict=True))

    def predict_window(self, clouds: list[np.ndarray], newest_T_scans: np.ndarray, place: np.ndarray | None = None
                       ) -> tuple[np.ndarray, float]:
        """The pose and confidence of the last of `clouds` (a drive's scans, oldest first, each with its pose in
        the last one's frame; `place`: the last one's descriptor, if computed already). One scan is `predict`."""
        newest_T_scans = np.asarray(newest_T_scans, np.float64)
        if newest_T_scans.shape != (len(clouds), 4, 4):
            raise WindowError(f"expected one 4x4 pose per scan of the window ({len(clouds)}), got an array of "
                              f"shape {newest_T_scans.shape}")
        if len(clouds) == 1:
            return self.predict(clouds[0], place)
        check_window_size(self.window, len(clouds), self.method)
        inputs = self._prepared(clouds)
        clouds = [np.asarray(c) for c in clouds]
        places = place_descriptors(clouds if place is None else clouds[:-1], self.config)
        if places is not None and place is not None:
            places = np.concatenate([places, np.asarray(place, np.float32)[None]])
        prediction = self.window_correspondences(inputs, places, newest_T_scans)
        return prediction.poses[0], float(self.pose_confidence(prediction, self.window.confidence)[0])


def inlier_features(prediction: SceneCoordinatePrediction) -> np.ndarray:
    """(B, 2): the inliers and outliers of each pose's RANSAC fit, what its confidence is a model of."""
    return np.column_stack([prediction.inliers, prediction.cells - prediction.inliers])


def prepare_scan(points: np.ndarray, config: ScrConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sensor-frame scan's grid image, cell centroids and cell counts."""
    points = np.asarray(points, np.float32)[:, :3]
    cells = grid_cells(points, config)
    centroids, counts = cell_centroids(points, cells, config)
    return grid_input(points, cells, config), centroids.astype(np.float32), counts


def load_scene_coordinates(folder: str | os.PathLike) -> SceneCoordinateRegressor:
    """A trained scene-coordinate model from its checkpoint folder (`lidarplace.training.scene_coordinates`
    writes it), for inference."""
    folder = Path(folder)
    try:
        meta = json.loads((folder / META).read_text())
        if meta.get("format") != FORMAT:
            raise PoseModelError(f"{folder}: scene-coordinate checkpoint format {meta.get('format')!r}; "
                                 f"expected {FORMAT!r} (retrain it with `lidarplace train-pose --method "
                                 "scene-coordinates`)")
        # a checkpoint from before `inner_m` existed used every point
        net = SceneCoordinateNet(ScrConfig.from_dict({"inner_m": 0.0, **meta["config"]}))
        net.load_state_dict(load_tensors((folder / WEIGHTS).read_bytes()))
        cells = meta["classes"]
        classes = WorldCells(tuple(cells["origin"]), cells["size"], cells["columns"], tuple(cells["keys"]))
        normalisation = PoseNormalisation(tuple(meta["normalisation"]["mean"]), meta["normalisation"]["scale"])
        confidence = _confidence_model(meta["confidence"])
        window = meta.get("window")
        if window is not None:
            window = ScanWindow(window["scans"], window["spacing_m"], _confidence_model(window["confidence"]))
    except (OSError, json.JSONDecodeError, KeyError, TypeError, RuntimeError) as error:
        raise PoseModelError(f"{folder}: unreadable scene-coordinate checkpoint ({error})") from None
    regressor = SceneCoordinateRegressor(net.eval(), classes, normalisation, meta.get("training", {}), confidence,
                                         window)
    if regressor.place_hash != meta.get("place_encoder_hash"):
        raise PoseModelError(f"{folder}: trained on the descriptors of another {net.config.place_encoder!r} "
                             "encoder (its weights changed since); retrain it with `lidarplace train-pose`")
    return regressor


def _confidence_model(fields: dict) -> ConfidenceModel:
    return ConfidenceModel(tuple(fields["coefficients"]), fields["position_m"], fields["orientation_deg"])
