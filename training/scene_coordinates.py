"""Training the scene-coordinate pose model (`lidarplace.models.scene_coordinates`) on one map.

Preparation (`prepare_views`, cached in `cache_dir` under a key of the sequence and the preparation settings):
every frame of a training sequence is seen from `views` virtual sensors, each moved from the driven one by a
random yaw (any heading), a translation of up to `translation` metres in the plane and `lift` in height, a roll
and pitch of up to `tilt_deg` and a random dropout of up to `dropout` of the points (PELoc's SSDA; the lateral
part stands in for its LTI; the tilt, because a mounting or a braking vehicle a degree off turns every cell's
heights). A moved sensor sees T^-1 p, while the world coordinates of every point stay what they were, so the
targets are exact. Each view is reduced once to its grid image, its cells' world and sensor-frame centroids and
counts, and its place descriptor (the frozen place encoder run on the moved cloud); validation frames are
prepared as driven. The place encoder dominates preparation (one descriptor a view).

Each epoch is one pass over the cached views in random order at a learning rate that falls along a cosine over
the epochs; each step trains on `cells_per_scan` occupied cells of every scan in the batch. After each epoch the
pose of every validation frame is solved; the best epoch by median position (m) plus orientation (deg) error is
kept. `train_state.pt` holds what resuming needs, written after every epoch. At the end the confidence is fitted
on the validation session, and with `window_scans` so is the confidence of a window of that many scans
(`ScanWindow`; the session's poses stand for its odometry); a rerun of a finished training only refits them.

Checkpoint folder: `model.safetensors` and `scr.json` (config, classes, map box, confidence, training record);
`validation.png` plots the validation errors per epoch.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
import torch.nn.functional as F
from pydantic import Field, model_validator
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from lidarplace.config import Config
from lidarplace.files import write_atomic
from lidarplace.models.pose_common import (
    PoseModelError,
    PoseNormalisation,
    place_descriptors,
    place_encoder,
)
from lidarplace.models.scene_coordinates import (
    FORMAT,
    META,
    WEIGHTS,
    ScanWindow,
    SceneCoordinateNet,
    SceneCoordinatePrediction,
    SceneCoordinateRegressor,
    ScrConfig,
    WorldCells,
    cell_centroids,
    grid_cells,
    grid_input,
    inlier_features,
    key_point_contrastive_loss,
    offset_targets,
    window_frames,
)
from lidarplace.scans.poses import pose_errors, travelled
from lidarplace.scans.sequence import open_sequence
from lidarplace.training.apr import Augmentation, augmentation_transform, error_summary, plot_validation, score_errors
from lidarplace.training.pose_state import cosine_schedule, logistic_confidence, resume, save_state

STATE, PLOT = "train_state.pt", "validation.png"
CACHE_VERSION = 2  # 2: views drawn by training.apr.augmentation_transform


class ScrTrainingConfig(Config):
    """A scene-coordinate training run (`lidarplace train-pose`; `lidarplace config show train-pose-scr`)."""

    error: ClassVar[type[Exception]] = PoseModelError

    epochs: int = Field(14, description="passes over the training views (a resumed run continues up to this number)")
    batch_size: int = Field(16, description="scans per step, at least 2")
    learning_rate: float = Field(1e-3, description="the peak of the cosine schedule")
    weight_decay: float = Field(1e-4, description="AdamW weight decay")
    seed: int = Field(0, description="seed of the views, the batches and the initial weights")
    views: int = Field(8, description="virtual sensors per training frame")
    translation: float = Field(4.0, description="metres: a view moves uniformly in +-value on x and y")
    lift: float = Field(0.1, description="metres: a view moves uniformly in +-value on z")
    tilt_deg: float = Field(2.0, description="degrees: a view's roll and pitch, uniform in +-value")
    dropout: float = Field(0.3, description="each view drops a uniform share in [0, dropout] of its points")
    cells_per_scan: int = Field(256, description="cells of each scan in the loss")
    offset_weight: float = Field(5.0, description="weight of the L1 of the offset and height beside the "
                                                  "cross-entropy of the world cell")
    contrastive_weight: float = Field(0.0, description="weight of PELoc's KP-CL (eq. 8 weighs it 2; 0: off); "
                                                       "needs model.contrastive_dim > 0, which `lidarplace "
                                                       "train-pose` sets to KP_CL_DIM where it is not given")
    contrastive_temperature: float = Field(0.15, description="temperature of KP-CL")
    max_minutes: float = Field(0.0, description="stop after the first epoch that ends past this wall time "
                                                "(0: no limit)")
    device: str = Field("cpu", description="torch device: cpu or cuda (cuda:N)")
    window_scans: int = Field(5, description=">= 2: also fit a window of that many scans of a drive (the query "
                                             "and earlier ones, with their odometry; `ScanWindow`) on the "
                                             "validation session after training; 0: none (docs/pose.md)")
    window_spacing_m: float = Field(15.0, description="metres of path between a window's scans")
    model: ScrConfig = Field(ScrConfig(), description="the model's grid, network and RANSAC")

    @model_validator(mode="after")
    def _check(self) -> ScrTrainingConfig:
        if self.epochs < 1 or self.batch_size < 2 or not self.learning_rate > 0 or self.weight_decay < 0:
            raise PoseModelError("epochs must be positive, the batch at least 2, the learning rate positive and "
                                 "the weight decay at least 0")
        if self.views < 1 or self.cells_per_scan < 1 or min(self.translation, self.lift, self.tilt_deg) < 0 \
                or not 0 <= self.dropout < 1:
            raise PoseModelError("views and cells_per_scan must be positive, translation, lift and tilt_deg at "
                                 "least 0, dropout in [0, 1)")
        if self.max_minutes < 0:
            raise PoseModelError("max_minutes must be at least 0")
        if self.contrastive_weight < 0 or (self.contrastive_weight > 0) != (self.model.contrastive_dim > 0):
            raise PoseModelError("KP-CL needs both contrastive_weight > 0 and model.contrastive_dim > 0 (or neither)")
        return self

    def check(self) -> None:
        """What only this machine can say (the device), and the window (whose errors are the window's own)."""
        if self.window_scans:
            ScanWindow(self.window_scans, self.window_spacing_m)
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise PoseModelError(f"device {self.device!r}: this torch build sees no CUDA device; use --device cpu")


@dataclass
class PreparedScans:
    images: np.ndarray  # (V, 4, R, S) float16
    world: np.ndarray  # (V, R*S, 3) float32 world centroid of each cell
    centroids: np.ndarray  # (V, R*S, 3) float32 sensor-frame centroid of each cell
    counts: np.ndarray  # (V, R*S) uint16
    places: np.ndarray | None  # (V, place_dim) float32
    poses: np.ndarray  # (V, 4, 4) world_T_sensor of each view
    frames: np.ndarray  # (V,) frame index in the sequence

    def save(self, path: Path) -> None:
        arrays = {key: value for key, value in asdict(self).items() if value is not None}
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        write_atomic(path, buffer.getvalue())

    @classmethod
    def load(cls, path: Path) -> PreparedScans:
        with np.load(path) as data:
            return cls(**{name: data[name] if name in data else None for name in cls.__dataclass_fields__})

    @classmethod
    def concatenate(cls, parts: list[PreparedScans]) -> PreparedScans:
        return cls(**{name: None if getattr(parts[0], name) is None else
                      np.concatenate([getattr(p, name) for p in parts]) for name in cls.__dataclass_fields__})


def default_cache_dir() -> Path:
    return Path(os.environ.get("LIDARPLACE_DATA", "var")) / "cache" / "scr"


def prepare_views(path: str | os.PathLike, config: ScrTrainingConfig, augmented: bool,
                  cache_dir: str | os.PathLike | None = None,
                  progress: Callable[[int, int], None] | None = None) -> PreparedScans:
    """The cached views of a sequence with poses (`views` moved ones per frame when `augmented`, else the
    driven frames), prepared now where the cache lacks them."""
    path = Path(path)
    sequence = open_sequence(path)
    if sequence.poses is None:
        raise PoseModelError(f"{path}: has no poses; pose-model training and validation need one pose per frame")
    model = config.model
    views = config.views if augmented else 1
    tilt = np.radians(config.tilt_deg)  # any yaw, a small roll and pitch, a shift in the plane and in height
    motion = Augmentation(translation=(config.translation, config.translation, config.lift),
                          rotation=(tilt, tilt, np.pi), reversal=0.0)
    settings = {"version": CACHE_VERSION, "path": str(path.resolve()), "frames": sequence.frames,
                "rings": model.rings, "ring_m": model.ring_m, "sectors": model.sectors, "z_range": list(model.z_range),
                "inner_m": model.inner_m, "grid": model.grid, "cell_m": model.cell_m,
                "place_encoder": model.place_encoder and place_encoder(model.place_encoder).config_hash,
                "augmented": augmented and {"views": views, "translation": config.translation,
                                            "lift": config.lift, "tilt_deg": config.tilt_deg,
                                            "dropout": config.dropout, "seed": config.seed}}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    digest.update(np.ascontiguousarray(sequence.poses, np.float64).tobytes())
    file = Path(cache_dir or default_cache_dir()) / f"{path.name}-scr-{digest.hexdigest()[:20]}.npz"
    if file.is_file():
        return PreparedScans.load(file)
    rng = np.random.default_rng(config.seed)
    parts = {name: [] for name in PreparedScans.__dataclass_fields__}
    for frame in range(len(sequence)):
        cloud = np.asarray(sequence.read(frame).points[:, :3], np.float32)
        pose = sequence.poses[frame]
        world = cloud @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
        moved_clouds = []
        for _ in range(views):
            transform = augmentation_transform(rng, motion) if augmented else np.eye(4)
            kept = rng.random(len(cloud)) >= rng.uniform(0.0, config.dropout) if augmented else slice(None)
            inverse = np.linalg.inv(transform).astype(np.float32)
            moved = cloud[kept] @ inverse[:3, :3].T + inverse[:3, 3]
            cells = grid_cells(moved, model)
            centroids, counts = cell_centroids(moved, cells, model)
            moved_clouds.append(moved)
            parts["images"].append(grid_input(moved, cells, model).astype(np.float16))
            parts["world"].append(cell_centroids(world[kept], cells, model)[0].astype(np.float32))
            parts["centroids"].append(centroids.astype(np.float32))
            parts["counts"].append(np.minimum(counts, 65535).astype(np.uint16))
            parts["poses"].append(pose @ transform)
            parts["frames"].append(frame)
        if model.place_encoder:
            parts["places"].append(place_descriptors(moved_clouds, model))
        if progress is not None:
            progress(frame + 1, len(sequence))
    prepared = PreparedScans(**{name: np.concatenate(values) if name == "places" and values else
                                (np.stack(values) if values else None) for name, values in parts.items()})
    prepared.save(file)
    return prepared


def _record(config: ScrTrainingConfig) -> dict:
    record = config.model_dump(mode="json")
    # a resumed run may change these; the window is fitted after training
    for budget in ("epochs", "max_minutes", "device", "window_scans", "window_spacing_m"):
        record.pop(budget)
    return record


def _labels(prepared: PreparedScans, classes: WorldCells, config: ScrConfig) -> tuple[np.ndarray, np.ndarray]:
    """(V, R*S) class of every cell (-1 where it gives no correspondence) and (V, R*S, 3) offset targets."""
    labels = np.where(prepared.counts >= config.min_points, classes.labels(prepared.world[..., :2]), -1)
    return labels.astype(np.int64), offset_targets(prepared.world, labels, classes).astype(np.float32)


def _solve(regressor: SceneCoordinateRegressor, prepared: PreparedScans):
    return regressor.correspondences(prepared.images.astype(np.float32), prepared.places, prepared.centroids,
                                     prepared.counts)


def solve_windows(regressor: SceneCoordinateRegressor, prepared: PreparedScans, window: ScanWindow,
                  odometry: np.ndarray) -> SceneCoordinatePrediction:
    """The pose of every frame of a session prepared as driven, each from its window (`window_frames` along the
    path of `odometry`, the frames' (N, 4, 4) poses in any one frame, which also bring them together)."""
    path_m, predictions = travelled(odometry), []
    for frame in range(len(prepared.images)):
        chosen = window_frames(path_m, frame, window)
        inputs = [(prepared.images[i].astype(np.float32), prepared.centroids[i], prepared.counts[i]) for i in chosen]
        newest_T_scans = np.linalg.inv(odometry[frame]) @ odometry[chosen]
        predictions.append(regressor.window_correspondences(
            inputs, None if prepared.places is None else prepared.places[chosen], newest_T_scans))
    return SceneCoordinatePrediction(*(np.concatenate([getattr(p, name) for p in predictions])
                                       for name in ("poses", "inliers", "cells")))


def _fitted_confidence(prediction: SceneCoordinatePrediction, truth: np.ndarray):
    position, rotation = pose_errors(prediction.poses, truth)
    right = (position <= 2.0) & (np.degrees(rotation) <= 5.0)
    return logistic_confidence(inlier_features(prediction), right), {"frames": len(right), "within": int(right.sum())}


def train_scene_coordinates(sequence_paths: list[str | os.PathLike], out: str | os.PathLike,
                            config: ScrTrainingConfig = ScrTrainingConfig(),
                            validation: str | os.PathLike | None = None,
                            cache_dir: str | os.PathLike | None = None,
                            progress: Callable[[str, int, int, dict], None] | None = None
                            ) -> SceneCoordinateRegressor:
    """Train a scene-coordinate pose model on the sequences of one map; keep the weights with the lowest
    validation errors (else the last), fit the confidence on the validation session, save all to `out` and
    return it. A run whose `train_state.pt` is in `out` resumes from its last finished epoch.

    `progress(stage, done, total, stats)` is called while preparing ("prepare") and after each step ("train")."""
    config.check()
    if not sequence_paths:
        raise PoseModelError("no map sequences to train on")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def prepare(path, augmented):
        return prepare_views(path, config, augmented, cache_dir,
                             None if progress is None else lambda d, t: progress("prepare", d, t, {}))

    views = PreparedScans.concatenate([prepare(path, True) for path in sequence_paths])
    checked = prepare(validation, False) if validation is not None else None
    occupied = views.counts >= config.model.min_points
    classes = WorldCells.of(views.world[occupied][:, :2].astype(np.float64), config.model.class_m)
    model = config.model.model_copy(update={"classes": len(classes.keys)})
    normalisation = PoseNormalisation.of(views.poses)  # the box of the views' poses: for refusing another map
    labels, offsets = _labels(views, classes, model)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    net = SceneCoordinateNet(model).to(config.device)
    optimiser = torch.optim.AdamW(net.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, len(views.images) // config.batch_size)
    schedule = cosine_schedule(optimiser, config.epochs * steps_per_epoch)
    identity = {"config": _record(config), "classes": asdict(classes)}
    history, best, epoch = resume(out / STATE, net, optimiser, schedule, rng, identity)
    regressor = SceneCoordinateRegressor(net, classes, normalisation)
    started = time.perf_counter() - sum(row["seconds"] for row in history)
    weights = torch.as_tensor(labels >= 0, dtype=torch.float32) + 1e-6  # a scan without cells draws any
    while epoch < config.epochs and not (epoch and config.max_minutes  # one epoch at least, for weights to keep
                                         and time.perf_counter() - started > 60 * config.max_minutes):
        net.train()
        epoch_started, losses, order = time.perf_counter(), [], rng.permutation(len(views.images))
        for step in range(steps_per_epoch):
            chosen = order[step * config.batch_size:(step + 1) * config.batch_size]
            generator = torch.Generator().manual_seed(int(rng.integers(2**31)))
            cells = torch.multinomial(weights[chosen], config.cells_per_scan, replacement=True, generator=generator)
            rows = torch.arange(len(chosen))[:, None]
            target = torch.as_tensor(labels[chosen])[rows, cells]
            image = torch.as_tensor(views.images[chosen].astype(np.float32), device=config.device)
            place = None if views.places is None else torch.as_tensor(views.places[chosen], device=config.device)
            trained = cells.to(config.device)
            features = net.cell_features(image, trained)
            logits, predicted = net.heads(features, place)
            target, valid = target.to(config.device), (target >= 0).to(config.device)
            loss = F.cross_entropy(logits.transpose(1, 2), target, ignore_index=-1)
            if config.contrastive_weight:
                loss = loss + config.contrastive_weight * key_point_contrastive_loss(
                    net, features, trained, config.contrastive_temperature, generator)
            if valid.any():
                wanted = torch.as_tensor(offsets[chosen], device=config.device)[rows, cells]
                loss = loss + config.offset_weight * (predicted - wanted).abs().sum(dim=-1)[valid].mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            losses.append(loss.item())
            if progress is not None:
                progress("train", epoch * steps_per_epoch + step + 1, config.epochs * steps_per_epoch,
                         {"epoch": epoch + 1, "loss": float(np.mean(losses)),
                          **(history[-1].get("validation", {}) if history else {})})
        epoch += 1
        row = {"epoch": epoch, "loss": float(np.mean(losses)), "learning_rate": schedule.get_last_lr()[0]}
        if checked is not None:
            position, rotation = pose_errors(_solve(regressor, checked).poses, checked.poses)
            row["validation"] = error_summary(position, np.degrees(rotation))
        row["seconds"] = time.perf_counter() - epoch_started
        history.append(row)
        score = score_errors(row["validation"]) if checked is not None else -epoch
        if best is None or score < best["score"]:
            best = {"epoch": epoch, "score": score}
            write_atomic(out / WEIGHTS, save_tensors({k: v.detach().cpu().contiguous()
                                                      for k, v in net.state_dict().items()}))
        save_state(out / STATE, net, optimiser, schedule, rng, history, best, epoch, identity)
        if checked is not None:
            plot_validation(history, out / PLOT, "scene-coordinate pose: validation errors per epoch")
    net.load_state_dict(load_tensors((out / WEIGHTS).read_bytes()))
    fitted_on = window_fitted_on = None
    if checked is not None:
        regressor.confidence, fitted_on = _fitted_confidence(_solve(regressor, checked), checked.poses)
    if config.window_scans:
        regressor.window = ScanWindow(config.window_scans, config.window_spacing_m)
        if checked is not None:  # the validation session's poses stand for its odometry
            confidence, window_fitted_on = _fitted_confidence(
                solve_windows(regressor, checked, regressor.window, checked.poses), checked.poses)
            regressor.window = replace(regressor.window, confidence=confidence)
    regressor.info = {"sequences": [str(p) for p in sequence_paths], "validation": None if validation is None
                      else str(validation), "views": len(views.images), "classes": len(classes.keys),
                      "epochs": epoch, "best_epoch": best["epoch"], "steps_per_epoch": steps_per_epoch,
                      "seconds": sum(row["seconds"] for row in history), "confidence_fitted_on": fitted_on,
                      "window_confidence_fitted_on": window_fitted_on,
                      "options": _record(config), "best_validation": history[best["epoch"] - 1].get("validation"),
                      "history": history}
    regressor.net.eval()
    save_meta(regressor, out)
    return regressor


def save_meta(regressor: SceneCoordinateRegressor, out: Path) -> None:
    meta = {"format": FORMAT, "method": regressor.method, "config": regressor.config.as_dict(),
            "classes": asdict(regressor.classes), "normalisation": asdict(regressor.normalisation),
            "confidence": asdict(regressor.confidence), "place_encoder_hash": regressor.place_hash,
            "window": None if regressor.window is None else asdict(regressor.window),
            "training": regressor.info}
    write_atomic(out / META, json.dumps(meta, indent=2).encode())
