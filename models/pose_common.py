"""What both map-free pose models (`lidarplace.models.apr`, `lidarplace.models.scene_coordinates`) share: their
errors, the pose normalisation, the confidence model, the rigid fit and the frozen place encoder whose
descriptor both take as a token. Numpy and scipy only: no torch."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.spatial.transform import Rotation


class PoseModelError(ValueError):
    """A pose model that cannot answer: a bad checkpoint, configuration or input; the message says what was
    expected."""


class WindowError(PoseModelError):
    """A window of earlier scans (their count, odometry or times) that the query or the pose model cannot take."""


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The 4x4 rigid transform T minimising |T source - target| over (N, 3) correspondences (Kabsch)."""
    source_mean, target_mean = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - source_mean).T @ (target - target_mean))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    transform = np.eye(4)
    transform[:3, :3] = vt.T @ flip @ u.T
    transform[:3, 3] = target_mean - transform[:3, :3] @ source_mean
    return transform


def log_quaternion(rotations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations -> (N, 3) log of the unit quaternion with w >= 0: the axis times half the angle."""
    return Rotation.from_matrix(rotations).as_rotvec() / 2.0


def rotation_from_log_quaternion(logs: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(2.0 * np.asarray(logs, np.float64)).as_matrix()


@dataclass(frozen=True)
class PoseNormalisation:
    """Per-map translation normalisation: t_normalised = (t - mean) / scale."""

    mean: tuple = (0.0, 0.0, 0.0)
    scale: float = 1.0

    @classmethod
    def of(cls, poses: np.ndarray) -> PoseNormalisation:
        positions = np.asarray(poses)[:, :3, 3]
        spread = float(np.abs(positions - positions.mean(axis=0)).max())
        return cls(tuple(float(v) for v in positions.mean(axis=0)), max(spread, 1.0))

    def targets(self, poses: np.ndarray) -> np.ndarray:
        """(N, 4, 4) world_T_sensor -> (N, 6) normalised translation and log-quaternion."""
        poses = np.asarray(poses, np.float64)
        translation = (poses[:, :3, 3] - np.asarray(self.mean)) / self.scale
        return np.concatenate([translation, log_quaternion(poses[:, :3, :3])], axis=1).astype(np.float32)

    def poses(self, outputs: np.ndarray) -> np.ndarray:
        outputs = np.asarray(outputs, np.float64)
        poses = np.repeat(np.eye(4)[None], len(outputs), axis=0)
        poses[:, :3, :3] = rotation_from_log_quaternion(outputs[:, 3:])
        poses[:, :3, 3] = outputs[:, :3] * self.scale + np.asarray(self.mean)
        return poses


@dataclass(frozen=True)
class ConfidenceModel:
    """The probability that a map-free pose is within `position_m` and `orientation_deg` of the truth: a logistic
    model of log(1 + features), fitted on a validation session (`lidarplace.training.pose_state`). The APR's
    features are how far its three heads disagree (metres, degrees), the scene-coordinate model's its RANSAC
    inliers and outliers. Without coefficients it is not calibrated, and each model says what it gives then."""

    coefficients: tuple = ()  # (bias, one weight per feature)
    position_m: float = 2.0
    orientation_deg: float = 5.0

    @property
    def calibrated(self) -> bool:
        return len(self.coefficients) > 1

    def __call__(self, features: np.ndarray) -> np.ndarray:
        bias, weights = self.coefficients[0], np.asarray(self.coefficients[1:])
        features = np.asarray(features, np.float64).reshape(-1, len(weights))
        return 1.0 / (1.0 + np.exp(-(bias + np.log1p(features) @ weights)))


@functools.cache
def place_encoder(name: str):
    from lidarplace.models.encoder import get_encoder

    return get_encoder(name)


class PlaceConfig(Protocol):
    """What `place_descriptors` reads of a pose model's config (`AprConfig`, `ScrConfig`)."""

    place_encoder: str
    place_dim: int


def place_descriptors(clouds: list[np.ndarray], config: PlaceConfig) -> np.ndarray | None:
    """(B, place_dim) descriptors of the config's place encoder, or None; clouds cropped to max_range."""
    if not config.place_encoder:
        return None
    encoder = place_encoder(config.place_encoder)
    if encoder.dim != config.place_dim:
        raise PoseModelError(f"place encoder {config.place_encoder!r} gives {encoder.dim}-d descriptors; the pose "
                             f"model expects {config.place_dim}")
    return encoder.encode_batch(clouds)
