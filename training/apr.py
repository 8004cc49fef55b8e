"""Training an APR on one map, in epochs over a cache of prepared frames, and its checkpoint.

Preparation (`prepare_sequence`, cached in `cache_dir` under a key of the sequence and the preparation
settings): every frame is cropped, seen from its driven pose and from each LTI offset, and each view is
reduced once to what a training step needs: the point branch's sampled points and their set-abstraction
groups (`lidarplace.models.apr.sample_groups`), the points its range image is projected from, and its pose.

SSDA (PELoc's single-trajectory data augmentation) works on the cached views: the sensor is moved virtually by
a random transform T (translation up to `translation` metres on x, y, z; roll, pitch and yaw up to `rotation`
radians; with probability `reversal` a half turn as if driving the other way). The points seen from the moved
sensor are T^-1 p and its pose is world_T_sensor @ T, so the world position of every point is unchanged
(tested); the groups stay valid, since a rigid motion keeps every distance, and the range image is projected
again from the moved points.

LTI (PELoc's lateral trajectory interpolation, Algorithm 1 in spirit): new trajectories beside the driven one.
A frame is moved sideways by an offset in `lti_offsets` (metres along the sensor's y axis), its points are
re-projected into the moved sensor's range image and only the nearest return of each pixel is kept (points a
nearer surface hides from the new viewpoint are dropped); the pose moves with it. Done once, at preparation.

RFT (PELoc's random frame truncation, `rft_ratio`): each epoch leaves out one random run of that share of every
trajectory's frames.

Each epoch is one pass over the map's frames in random order (a frame is drawn as driven, or with probability
`lti_probability` from one of its lateral views), at a learning rate that falls along a cosine over the
epochs; after each, the median errors on the validation session decide whether the weights are the best so
far. `train_state.pt` in the output folder holds what resuming needs and is written after every epoch; a
rerun with more epochs goes on from there, its cosine stretched to the new end.

Checkpoint folder: `model.safetensors` (the best weights) and `apr.json` (config, pose normalisation,
confidence model, training record), written atomically; `validation.png` plots the validation errors per epoch.
A database carries a pose model in `<database>/pose_model/`.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from pydantic import Field, model_validator
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from scipy.spatial.transform import Rotation

from lidarplace.config import Config
from lidarplace.files import write_atomic
from lidarplace.models.apr import (
    FORMAT,
    META,
    WEIGHTS,
    AprConfig,
    AprNet,
    PoseRegressor,
    answer_head,
    batch_groups,
    head_spreads,
    last_centres,
    network_poses,
    project_range,
    range_cloud,
    sample_groups,
    sample_points,
)
from lidarplace.models.apr_config import AprError
from lidarplace.models.pose_common import (
    ConfidenceModel,
    PoseNormalisation,
    place_descriptors,
    place_encoder,
)
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.preprocess import crop_range, transform_points
from lidarplace.scans.projections import range_image_pixels, range_image_size
from lidarplace.scans.sequence import open_sequence
from lidarplace.training.pose_state import cosine_schedule, logistic_confidence, resume, save_state

STATE, PLOT = "train_state.pt", "validation.png"
CACHE_VERSION = 1


class Augmentation(Config):
    """SSDA: a random sensor motion, with the matching pose."""

    error: ClassVar[type[Exception]] = AprError

    translation: tuple[float, float, float] = Field((3.0, 3.0, 1.0), description="metres, uniform in +-value per "
                                                                                 "axis")
    rotation: tuple[float, float, float] = Field(
        (float(np.radians(3.0)), float(np.radians(3.0)), float(np.radians(20.0))),
        description="radians of roll, pitch and yaw, each uniform in +-value")
    reversal: float = Field(0.2, description="probability of an added half turn of yaw")


def augmentation_transform(rng: np.random.Generator, augmentation: Augmentation) -> np.ndarray:
    """A random sensor motion T (4x4): the augmented pose is pose @ T."""
    roll, pitch, yaw = (rng.uniform(-limit, limit) for limit in augmentation.rotation)
    if rng.random() < augmentation.reversal:
        yaw += np.pi
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
    transform[:3, 3] = [rng.uniform(-limit, limit) for limit in augmentation.translation]
    return transform


def augment(points: np.ndarray, pose: np.ndarray, transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The cloud and pose of a sensor moved by `transform`: (T^-1 p, pose @ T)."""
    return transform_points(points, np.linalg.inv(transform)), pose @ transform


def lateral_view(points: np.ndarray, pose: np.ndarray, offset: float, sensor: str) -> tuple[np.ndarray, np.ndarray]:
    """The cloud and pose of the sensor moved `offset` metres to its left (negative: right), re-projected so
    that each pixel of its range image keeps only its nearest return."""
    shift = np.eye(4)
    shift[1, 3] = offset
    moved, moved_pose = augment(points, pose, shift)
    row, column, ranges, inside = range_image_pixels(moved, sensor)
    cells = row * range_image_size(sensor)[1] + column
    order = np.lexsort((ranges, cells))
    first = order[np.r_[True, cells[order][1:] != cells[order][:-1]]] if len(order) else order
    return moved[np.flatnonzero(inside)[first]], moved_pose


class TrainingConfig(Config):
    """An APR training run (`lidarplace train-pose --method apr`; `lidarplace config show train-pose-apr`)."""

    error: ClassVar[type[Exception]] = AprError

    epochs: int = Field(80, description="passes over the training views (a resumed run continues up to this number)")
    batch_size: int = Field(16, description="scans per step")
    learning_rate: float = Field(3e-4, description="the peak of the cosine schedule")
    weight_decay: float = Field(0.0, description="Adam weight decay (APR-BiCA: 5e-4)")
    seed: int = Field(0, description="seed of the augmentation, the batches and the initial weights")
    augment: bool = Field(True, description="SSDA augmentation: virtual sensor motion with the matching pose")
    lti_offsets: tuple[float, ...] = Field((-2.0, -1.0, 1.0, 2.0), description="metres: lateral views (LTI) of "
                                                                               "each frame; [] turns LTI off")
    lti_probability: float = Field(0.5, description="probability that a step draws a lateral view")
    rft_ratio: float = Field(0.0, description="PELoc's RFT: each epoch leaves out one random run of this share of "
                                              "every trajectory's frames, so the model cannot lean on the "
                                              "trajectory being continuous (PELoc: 0.05); off by default, since "
                                              "it made the pose benchmark's APR worse (docs/apr.md)")
    max_minutes: float = Field(0.0, description="stop after the first epoch that ends past this wall time "
                                                "(0: no limit)")
    anchor_spacing: float = Field(5.0, description="metres between the anchors of the heads' anchor "
                                                   "classification (0: none)")
    place_warmup_steps: int = Field(3000, description="steps of place_batch cached place descriptors (no point or "
                                                      "range branch: 35 ms each on one loaded core) that train the "
                                                      "place pathway and the heads before the first epoch: the "
                                                      "place descriptor alone tells the anchor (docs/pose.md)")
    place_batch: int = Field(64, description="descriptors per place warm-up step")
    device: str = Field("cpu", description="torch device: cpu or cuda (cuda:N)")
    model: AprConfig = Field(AprConfig(), description="the APR's sizes and options")
    augmentation: Augmentation = Field(Augmentation(), description="SSDA's random sensor motion")

    @model_validator(mode="after")
    def _check(self) -> TrainingConfig:
        if self.epochs < 1 or self.batch_size < 1 or not self.learning_rate > 0 or self.weight_decay < 0:
            raise AprError("epochs, batch size and learning rate must be positive, weight decay at least 0")
        if not 0 <= self.rft_ratio < 1:
            raise AprError(f"rft_ratio must be in [0, 1), got {self.rft_ratio}")
        if not 0 <= self.lti_probability <= 1 or self.max_minutes < 0 or self.anchor_spacing < 0:
            raise AprError("lti_probability must be in [0, 1], max_minutes and anchor_spacing at least 0")
        return self

    def check(self) -> None:
        """What only this machine can say: whether the device is there."""
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise AprError(f"device {self.device!r}: this torch build sees no CUDA device; use --device cpu")


@dataclass
class PreparedViews:
    """Cached views of a sequence's frames: V views of F frames (view 0 as driven, then one per LTI offset)."""

    points: np.ndarray  # (V, N, 3) float32, the point branch's sampled points, metres
    range_points: np.ndarray  # (sum of the views' sizes, C) float32, every view's range-image points in turn
    range_offsets: np.ndarray  # (V + 1,) int64 start of each view's range points in `range_points`
    centres: list[np.ndarray]  # per level (V, S) int32
    neighbours: list[np.ndarray | None]  # per level (V, S, K) int32, None for a level without a radius
    poses: np.ndarray  # (V, 4, 4)
    frames: np.ndarray  # (V,) frame index within the sequence
    offsets: np.ndarray  # (V,) lateral offset in metres (0: as driven)
    places: np.ndarray | None = None  # (V, place_dim) place-encoder descriptors, where the config names one

    def range_cloud(self, view: int) -> np.ndarray:
        return self.range_points[self.range_offsets[view]:self.range_offsets[view + 1]]

    def groups(self, view: int) -> list[tuple]:
        return [(c[view], None if n is None else n[view]) for c, n in zip(self.centres, self.neighbours,
                                                                              strict=True)]

    def save(self, path: Path) -> None:
        arrays = {"points": self.points, "range_points": self.range_points, "range_offsets": self.range_offsets,
                  "poses": self.poses, "frames": self.frames, "offsets": self.offsets}
        if self.places is not None:
            arrays["places"] = self.places
        for level, (c, n) in enumerate(zip(self.centres, self.neighbours, strict=True)):
            arrays[f"centres_{level}"] = c
            if n is not None:
                arrays[f"neighbours_{level}"] = n
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path, levels: int) -> PreparedViews:
        with np.load(path) as data:
            return cls(data["points"], data["range_points"], data["range_offsets"],
                       [data[f"centres_{level}"] for level in range(levels)],
                       [data[f"neighbours_{level}"] if f"neighbours_{level}" in data else None
                        for level in range(levels)],
                       data["poses"], data["frames"], data["offsets"], data["places"] if "places" in data else None)


def _preparation_key(path: Path, poses: np.ndarray, frames: list[str], config: AprConfig,
                     offsets: tuple) -> str:
    settings = {"version": CACHE_VERSION, "path": str(path.resolve()), "frames": frames,
                "points": config.points, "sample_voxel": config.sample_voxel, "point_scale": config.point_scale,
                "set_abstraction": config.set_abstraction, "range_points": config.range_points,
                "max_range": config.max_range, "sensor": config.sensor, "offsets": list(offsets),
                "place_encoder": config.place_encoder and place_encoder(config.place_encoder).config_hash}
    if config.point_backbone == "randla":  # other points and groups (PointNet++ caches keep their keys)
        settings["randla_levels"] = config.randla_levels
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    digest.update(np.ascontiguousarray(poses, np.float64).tobytes())
    return digest.hexdigest()[:20]


def default_cache_dir() -> Path:
    return Path(os.environ.get("LIDARPLACE_DATA", "var")) / "cache" / "apr"


def prepare_sequence(path: str | os.PathLike, config: AprConfig, lti_offsets: tuple = (),
                     cache_dir: str | os.PathLike | None = None,
                     progress: Callable[[int, int], None] | None = None) -> PreparedViews:
    """The cached views of every frame of a sequence with poses, prepared now if the cache lacks them."""
    path = Path(path)
    sequence = open_sequence(path)
    if sequence.poses is None:
        raise AprError(f"{path}: has no poses; APR training and validation need one pose per frame")
    offsets = (0.0, *(float(o) for o in lti_offsets))
    cache = Path(cache_dir or default_cache_dir())
    file = cache / f"{path.name}-{_preparation_key(path, sequence.poses, sequence.frames, config, offsets)}.npz"
    levels = config.point_levels
    if file.is_file():
        return PreparedViews.load(file, levels)
    points, clouds, groups, poses, frames, view_offsets, places = [], [], [], [], [], [], []
    for frame in range(len(sequence)):
        cloud = crop_range(sequence.read(frame).points, 0.0, config.max_range)
        for offset in offsets:
            view, pose = (cloud, sequence.poses[frame]) if offset == 0 else \
                lateral_view(cloud, sequence.poses[frame], offset, config.sensor)
            if len(view) < 2:
                raise AprError(f"{path}: frame {frame} has {len(view)} points within {config.max_range:g} m")
            sampled = sample_points(view, config, seed=frame)
            if config.place_encoder:
                places.append(place_descriptors([view], config)[0])
            points.append(sampled)
            clouds.append(range_cloud(view, config, seed=frame))
            groups.append(sample_groups(sampled, config, seed=frame))
            poses.append(pose)
            frames.append(frame)
            view_offsets.append(offset)
        if progress is not None:
            progress(frame + 1, len(sequence))
    sizes = np.array([0] + [len(c) for c in clouds])
    prepared = PreparedViews(
        np.stack(points), np.concatenate(clouds).astype(np.float32), np.cumsum(sizes),
        [np.stack([g[level][0] for g in groups]).astype(np.int32) for level in range(levels)],
        [None if groups[0][level][1] is None else np.stack([g[level][1] for g in groups]).astype(np.int32)
         for level in range(levels)],
        np.stack(poses), np.array(frames), np.array(view_offsets), np.stack(places) if places else None)
    prepared.save(file)
    return prepared


def trajectory_anchors(positions: np.ndarray, spacing: float) -> np.ndarray:
    """Positions of the trajectory no two of which are closer than `spacing` metres (greedy, in order)."""
    chosen = []
    for position in positions:
        if not chosen or np.min(np.linalg.norm(np.asarray(chosen)[:, :2] - position[:2], axis=1)) >= spacing:
            chosen.append(position)
    return np.asarray(chosen)


def rft_frames(lengths: list[int], ratio: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of the frames of consecutive trajectories of `lengths` frames, less one random contiguous run of
    `ratio` of each trajectory (at least one frame when ratio > 0)."""
    kept, start = [], 0
    for length in lengths:
        cut = max(1, int(length * ratio)) if ratio > 0 and length > 1 else 0
        first = int(rng.integers(0, length - cut + 1))
        frames = np.arange(start, start + length)
        kept.append(np.concatenate([frames[:first], frames[first + cut:]]))
        start += length
    return np.concatenate(kept)


@dataclass
class _MapViews:
    """The training views of all map sequences by frame of the map (the sequences' frames in turn): `driven[f]`
    is frame f's (sequence, view) as driven, `lateral[f]` its lateral views."""

    prepared: list[PreparedViews]
    driven: list[tuple[int, int]] = field(default_factory=list)
    lateral: list[list[tuple[int, int]]] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)

    def __post_init__(self):
        for s, prepared in enumerate(self.prepared):
            frames = int(prepared.frames.max()) + 1
            self.lengths.append(frames)
            for frame in range(frames):
                views = np.flatnonzero(prepared.frames == frame)
                self.driven += [(s, int(v)) for v in views if prepared.offsets[v] == 0]
                self.lateral.append([(s, int(v)) for v in views if prepared.offsets[v] != 0])

    def poses(self) -> np.ndarray:
        return np.stack([self.prepared[s].poses[v] for s, v in self.driven])


def _batch(views: list[tuple[PreparedViews, int]], config: TrainingConfig, rng: np.random.Generator | None,
           normalisation: PoseNormalisation, device: str) -> tuple:
    """Network inputs, pose targets, scene-coordinate targets (where the network regresses them) and place
    descriptors (where it takes them) of cached views, each moved by a fresh SSDA transform when `rng` is
    given."""
    points, images, groups, poses, scene, places = [], [], [], [], [], []
    for prepared, view in views:
        sampled, cloud, pose = prepared.points[view], prepared.range_cloud(view), prepared.poses[view]
        if rng is not None and config.augment:
            transform = augmentation_transform(rng, config.augmentation)
            sampled, _ = augment(sampled, pose, transform)
            cloud, pose = augment(cloud, pose, transform)
        points.append(sampled)
        images.append(project_range(cloud, config.model))
        groups.append(prepared.groups(view))
        poses.append(pose)
        if prepared.places is not None:
            places.append(prepared.places[view])
        if config.model.scene_coordinates:
            world = transform_points(last_centres(sampled, groups[-1]), pose)[:, :3]
            scene.append((world - np.asarray(normalisation.mean)) / normalisation.scale)
    return (torch.as_tensor(np.stack(points), device=device), torch.as_tensor(np.stack(images), device=device),
            batch_groups(groups, device), torch.as_tensor(normalisation.targets(np.stack(poses)), device=device),
            torch.as_tensor(np.stack(scene), dtype=torch.float32, device=device) if scene else None,
            torch.as_tensor(np.stack(places), device=device) if places else None)


def _head_poses(net: AprNet, prepared: PreparedViews, normalisation: PoseNormalisation,
                batch: int = 32) -> dict[str, np.ndarray]:
    """Per head, the (V, 4, 4) poses the network gives for the driven views of a prepared sequence."""
    views = np.flatnonzero(prepared.offsets == 0)
    outputs = []
    for start in range(0, len(views), batch):
        chosen = views[start:start + batch]
        outputs.append(network_poses(
            net, normalisation, prepared.points[chosen],
            np.stack([project_range(prepared.range_cloud(v), net.config) for v in chosen]),
            [prepared.groups(v) for v in chosen], None if prepared.places is None else prepared.places[chosen]))
    return {name: np.concatenate([o[name] for o in outputs]) for name in outputs[0]}


def error_summary(position: np.ndarray, degrees: np.ndarray) -> dict:
    """Median and 90th percentile of position (m) and orientation (deg) errors."""
    return {"position_median_m": float(np.median(position)), "orientation_median_deg": float(np.median(degrees)),
            "position_p90_m": float(np.percentile(position, 90)),
            "orientation_p90_deg": float(np.percentile(degrees, 90))}


def validation_errors(head_poses: dict[str, np.ndarray], truth: np.ndarray, head: str = "fused") -> dict:
    position, rotation = pose_errors(head_poses[head], truth)
    return error_summary(position, np.degrees(rotation))


def fit_confidence(head_poses: dict[str, np.ndarray], truth: np.ndarray, head: str = "fused",
                   position_m: float = 2.0, orientation_deg: float = 5.0) -> tuple[ConfidenceModel, dict]:
    """A logistic model of whether the answer's pose (`head`) is within the tolerances, from the heads'
    spreads."""
    position, rotation = pose_errors(head_poses[head], truth)
    right = (position <= position_m) & (np.degrees(rotation) <= orientation_deg)
    confidence = logistic_confidence(head_spreads(head_poses), right, position_m, orientation_deg)
    return confidence, {"frames": len(right), "within": int(right.sum())}


def score_errors(errors: dict) -> float:
    """What picks the best epoch: metres and degrees of the medians, added (the targets are 2 m and 2 deg)."""
    return errors["position_median_m"] + errors["orientation_median_deg"]


def plot_validation(history: list[dict], path: Path,
                    title: str = "APR validation errors per epoch (the answer's pose)") -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [row for row in history if "validation" in row]
    if not rows:
        return
    epochs = [row["epoch"] for row in rows]
    figure, left = plt.subplots(figsize=(7, 4))
    left.plot(epochs, [r["validation"]["position_median_m"] for r in rows], "o-", color="tab:blue",
              label="position median (m)")
    left.plot(epochs, [r["validation"]["position_p90_m"] for r in rows], ":", color="tab:blue",
              label="position 90th percentile (m)")
    left.set_xlabel("epoch")
    left.set_ylabel("metres", color="tab:blue")
    left.set_yscale("log")
    right = left.twinx()
    right.plot(epochs, [r["validation"]["orientation_median_deg"] for r in rows], "s-", color="tab:red",
               label="orientation median (deg)")
    right.set_ylabel("degrees", color="tab:red")
    right.set_yscale("log")
    for axis in (left, right):
        axis.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        axis.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    figure.legend(loc="lower left", bbox_to_anchor=(0.08, 0.12), fontsize=8)
    left.set_title(title)
    left.grid(True, which="both", alpha=0.3)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    plt.close(figure)
    write_atomic(path, buffer.getvalue())


def _record(config: TrainingConfig) -> dict:
    record = config.model_dump(mode="json")
    for budget in ("epochs", "max_minutes", "device"):  # a resumed run may change these
        record.pop(budget)
    return record


def train_pose_model(sequence_paths: list[str | os.PathLike], out: str | os.PathLike,
                     config: TrainingConfig = TrainingConfig(), validation: str | os.PathLike | None = None,
                     cache_dir: str | os.PathLike | None = None,
                     progress: Callable[[str, int, int, dict], None] | None = None) -> PoseRegressor:
    """Train an APR on the sequences of one map; keep the weights with the lowest validation errors (else the
    last), fit the confidence on the validation session, save all to `out` and return it. A run whose
    `train_state.pt` is in `out` resumes from its last finished epoch.

    `progress(stage, done, total, stats)` is called while preparing ("prepare") and after each step ("train")."""
    config.check()
    if not sequence_paths:
        raise AprError("no map sequences to train on")
    out = Path(out)
    model = config.model

    def prepare(path, offsets):
        return prepare_sequence(path, model, offsets, cache_dir,
                                None if progress is None else lambda d, t: progress("prepare", d, t, {}))

    views = _MapViews([prepare(path, config.lti_offsets) for path in sequence_paths])
    checked = prepare(validation, ()) if validation is not None else None
    map_poses = views.poses()
    normalisation = PoseNormalisation.of(map_poses)
    anchors = trajectory_anchors(map_poses[:, :3, 3], config.anchor_spacing) if config.anchor_spacing else None
    if anchors is not None:
        model = model.model_copy(update={"anchors": len(anchors)})
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = AprNet(model)
    if anchors is not None:
        net.set_anchors((anchors - np.asarray(normalisation.mean)) / normalisation.scale,
                        config.anchor_spacing / normalisation.scale)
    net = net.to(config.device)
    optimiser = torch.optim.Adam(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(views.driven) / config.batch_size)
    schedule = cosine_schedule(optimiser, config.epochs * steps_per_epoch)
    identity = {"config": _record(config), "normalisation": asdict(normalisation)}
    history, best, epoch = resume(out / STATE, net, optimiser, schedule, rng, identity)
    started = time.perf_counter() - sum(row["seconds"] for row in history)
    if epoch == 0 and model.place_encoder and config.place_warmup_steps:
        _warm_up_place(net, views, normalisation, config, rng)
    truth = None if checked is None else checked.poses[checked.offsets == 0]
    while epoch < config.epochs and not (epoch and config.max_minutes  # one epoch at least, for weights to keep
                                         and time.perf_counter() - started > 60 * config.max_minutes):
        net.train()
        pool = rft_frames(views.lengths, config.rft_ratio, rng)
        order = rng.permutation(pool)
        seconds = {"data": 0.0, "forward": 0.0, "backward": 0.0}
        epoch_started, losses = time.perf_counter(), []
        for step in range(steps_per_epoch):
            tick = time.perf_counter()
            chosen = []
            for frame in order[step * config.batch_size:(step + 1) * config.batch_size]:
                lateral = views.lateral[frame]
                s, v = lateral[rng.integers(len(lateral))] if lateral and rng.random() < config.lti_probability \
                    else views.driven[frame]
                chosen.append((views.prepared[s], v))
            if len(chosen) < 2:  # a batch norm needs two samples
                continue
            points, images, groups, target, scene, places = _batch(chosen, config, rng, normalisation, config.device)
            seconds["data"] += time.perf_counter() - tick
            tick = time.perf_counter()
            loss = net.loss(net(points, images, groups, places), target, scene)
            seconds["forward"] += time.perf_counter() - tick
            tick = time.perf_counter()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            seconds["backward"] += time.perf_counter() - tick
            losses.append(loss.item())
            if progress is not None:
                progress("train", epoch * steps_per_epoch + step + 1, config.epochs * steps_per_epoch,
                         {"epoch": epoch + 1, "loss": float(np.mean(losses)),
                          **(history[-1].get("validation", {}) if history else {})})
        epoch += 1
        row = {"epoch": epoch, "loss": float(np.mean(losses)), "learning_rate": schedule.get_last_lr()[0],
               "step_seconds": {k: v / steps_per_epoch for k, v in seconds.items()}}
        if checked is not None:
            poses = _head_poses(net, checked, normalisation)
            row["validation"] = validation_errors(poses, truth, answer_head(model))
            if "scene" in poses:
                row["validation_fused"] = validation_errors(poses, truth, "fused")
        row["seconds"] = time.perf_counter() - epoch_started
        history.append(row)
        score = score_errors(row["validation"]) if checked is not None else -epoch
        if best is None or score < best["score"]:
            best = {"epoch": epoch, "score": score}
            _save_weights(net, out)
        save_state(out / STATE, net, optimiser, schedule, rng, history, best, epoch, identity)
        if checked is not None:
            plot_validation(history, out / PLOT)
    net.load_state_dict(load_tensors((out / WEIGHTS).read_bytes()))
    confidence, fitted_on = ConfidenceModel(), None
    if checked is not None:
        confidence, fitted_on = fit_confidence(_head_poses(net, checked, normalisation), truth, answer_head(model))
    info = {"sequences": [str(p) for p in sequence_paths], "validation": None if validation is None else
            str(validation), "frames": len(views.driven), "epochs": epoch, "best_epoch": best["epoch"],
            "steps_per_epoch": steps_per_epoch, "seconds": sum(row["seconds"] for row in history),
            "confidence_fitted_on": fitted_on, "options": _record(config),
            "best_validation": history[best["epoch"] - 1].get("validation"), "history": history}
    regressor = PoseRegressor(net.eval(), normalisation, info, confidence)
    _save_meta(regressor, out)
    return regressor


def _warm_up_place(net: AprNet, views: _MapViews, normalisation: PoseNormalisation, config: TrainingConfig,
                   rng: np.random.Generator) -> None:
    """Train the place pathway and the heads on the cached descriptors of every view (driven and lateral); the
    loss weights alpha and beta stay as they are, since the orientation cannot be learnt from a descriptor that
    does not see yaw."""
    places = torch.as_tensor(np.concatenate([p.places for p in views.prepared]), device=config.device)
    targets = torch.as_tensor(normalisation.targets(np.concatenate([p.poses for p in views.prepared])),
                              device=config.device)
    weights = {id(net.alpha), id(net.beta)}
    optimiser = torch.optim.Adam([p for p in net.parameters() if id(p) not in weights], lr=config.learning_rate)
    net.train()
    for _ in range(config.place_warmup_steps):
        chosen = torch.as_tensor(rng.integers(len(places), size=config.place_batch), device=config.device)
        loss = net.loss(net.place_only(places[chosen]), targets[chosen])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()


def _save_weights(net: AprNet, out: Path) -> None:
    tensors = {name: value.detach().cpu().contiguous() for name, value in net.state_dict().items()}
    write_atomic(out / WEIGHTS, save_tensors(tensors))


def _save_meta(regressor: PoseRegressor, out: Path) -> None:
    meta = {"format": FORMAT, "config": regressor.net.config.as_dict(),
            "normalisation": asdict(regressor.normalisation), "confidence": asdict(regressor.confidence),
            "place_encoder_hash": regressor.place_hash, "training": regressor.info}
    write_atomic(out / META, json.dumps(meta, indent=2).encode())
