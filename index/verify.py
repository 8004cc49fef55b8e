"""Verification of retrieved places by registration: the query's relative and world pose, and a confidence.

For each candidate place the query scan is registered onto the place's scan (both voxel-downsampled):
1. initial yaw: the one the encoder's re-ranking reported (ScanContext's column shift), else ScanContext's
   shift computed here on the two clouds, else a given prior (an APR estimate);
2. coarse-to-fine ICP (open3d generalised ICP or point-to-plane) over `voxel_sizes`, the correspondence
   distance `distance_factor` voxels at each level;
3. fitness (share of query points with a place point within `fitness_distance`) and inlier RMSE at the finest
   level.

The result is place_T_query (maps query points into the place's sensor frame); the query's world pose is
world_T_place @ place_T_query. Conventions: yaw = atan2(R[1, 0], R[0, 0]) of place_T_query, which matches
ScanContext's candidate_R_query = Rz(yaw).

Confidence: a logistic model of (fitness, inlier RMSE / fitness distance, descriptor distance) fitted by
`lidarplace.index.calibrate` on a sequence with ground truth; a candidate is verified when its confidence
reaches the calibrated threshold. Without a calibration the confidence is the fitness itself and the
threshold `UNCALIBRATED_FITNESS` (say so: `calibrated` is False in every result).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from lidarplace.index.database import Match
from lidarplace.index.errors import DatabaseError
from lidarplace.index.place_scans import DEFAULT_VOXEL, PlaceScans, downsample
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.io import write_atomic
from lidarplace.scans.preprocess import as_cloud

CALIBRATION_FILE = "pose_calibration.json"
UNCALIBRATED_FITNESS = 0.6
_registration = o3d.pipelines.registration


class VerificationError(ValueError):
    """A registration or verification that cannot run as asked; the message says what was expected."""


@dataclass(frozen=True)
class RegistrationConfig:
    voxel_sizes: tuple[float, ...] = (1.0, 0.5, 0.25)
    distance_factor: float = 3.0
    iterations: int = 30
    method: str = "point-to-plane"  # or "gicp"
    fitness_distance: float = 0.5
    # initial yaws tried at the coarsest level: the given one and evenly spaced turns from it; the fittest goes on
    yaw_hypotheses: int = 1

    def __post_init__(self):
        sizes = tuple(float(v) for v in self.voxel_sizes)
        if not sizes or any(not v > 0 for v in sizes):
            raise VerificationError(f"voxel_sizes must be positive metres, got {self.voxel_sizes}")
        if self.method not in ("gicp", "point-to-plane"):
            raise VerificationError(f"unknown ICP method {self.method!r}; expected 'gicp' or 'point-to-plane'")
        if not self.distance_factor > 0 or not self.fitness_distance > 0 or self.iterations < 1 \
                or self.yaw_hypotheses < 1:
            raise VerificationError("distance_factor, fitness_distance, iterations and yaw_hypotheses must be "
                                    "positive")
        object.__setattr__(self, "voxel_sizes", sizes)


@dataclass(frozen=True)
class Registration:
    place_T_query: np.ndarray  # 4x4
    fitness: float
    inlier_rmse: float
    initial_yaw: float
    information: np.ndarray  # 6x6, open3d order (rotation x y z, translation x y z)
    seconds: float

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.place_T_query[1, 0], self.place_T_query[0, 0]))

    @property
    def translation(self) -> float:
        return float(np.linalg.norm(self.place_T_query[:3, 3]))


def yaw_matrix(yaw: float) -> np.ndarray:
    transform = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    transform[:2, :2] = [[c, -s], [s, c]]
    return transform


def scancontext_yaw(query: np.ndarray, place: np.ndarray) -> float:
    """candidate_R_query yaw from ScanContext's column shift between two clouds."""
    context = ScanContext()
    reranked = context.rerank(context.context(query), context.context(place)[None])
    return float(reranked.yaws[0])


def _cloud(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel, max_nn=30))
    return cloud


def register(query: np.ndarray, place: np.ndarray, initial_yaw: float | None = None,
             config: RegistrationConfig = RegistrationConfig()) -> Registration:
    """Register the query cloud onto the place cloud (both sensor frames): place_T_query and its quality."""
    query, place = as_cloud(query, "query cloud"), as_cloud(place, "place cloud")
    start = time.perf_counter()
    if initial_yaw is None:
        initial_yaw = scancontext_yaw(query, place)
    if config.method == "gicp":
        estimation = _registration.TransformationEstimationForGeneralizedICP()
        icp = _registration.registration_generalized_icp
    else:
        estimation = _registration.TransformationEstimationPointToPlane()
        icp = _registration.registration_icp
    criteria = _registration.ICPConvergenceCriteria(max_iteration=config.iterations)
    turns = initial_yaw + 2.0 * np.pi * np.arange(config.yaw_hypotheses) / config.yaw_hypotheses
    transform = yaw_matrix(initial_yaw)
    for level, voxel in enumerate(config.voxel_sizes):
        source, target = _cloud(query, voxel), _cloud(place, voxel)
        if len(source.points) < 10 or len(target.points) < 10:
            raise VerificationError(
                f"too few points to register at voxel {voxel} m ({len(source.points)} query, "
                f"{len(target.points)} place); expected at least 10 each"
            )
        starts = [yaw_matrix(yaw) for yaw in turns] if level == 0 else [transform]
        results = [icp(source, target, config.distance_factor * voxel, start, estimation, criteria)
                   for start in starts]
        transform = max(results, key=lambda result: result.fitness).transformation
    quality = _registration.evaluate_registration(source, target, config.fitness_distance, transform)
    information = _registration.get_information_matrix_from_point_clouds(
        source, target, config.fitness_distance, transform)
    return Registration(place_T_query=np.asarray(transform), fitness=float(quality.fitness),
                        inlier_rmse=float(quality.inlier_rmse), initial_yaw=float(initial_yaw),
                        information=np.asarray(information), seconds=time.perf_counter() - start)


@dataclass(frozen=True)
class Calibration:
    """How a registration becomes a confidence, and the thresholds that reach a target precision."""

    calibrated: bool = False
    coefficients: tuple[float, float, float] = (0.0, 0.0, 0.0)  # fitness, rmse / fitness distance, distance
    intercept: float = 0.0
    confidence_threshold: float = UNCALIBRATED_FITNESS
    descriptor_threshold: float | None = None  # top-1 descriptor distance below which retrieval alone is right
    target_precision: float | None = None
    report: dict = field(default_factory=dict)  # what calibration measured (precision, recall, counts)

    def confidence(self, registration: Registration, descriptor_distance: float,
                   config: RegistrationConfig = RegistrationConfig()) -> float:
        if not self.calibrated:
            return registration.fitness
        features = np.array([registration.fitness, registration.inlier_rmse / config.fitness_distance,
                             descriptor_distance])
        return float(1.0 / (1.0 + np.exp(-(features @ np.asarray(self.coefficients) + self.intercept))))

    def save(self, database_path: str | Path) -> Path:
        path = Path(database_path) / CALIBRATION_FILE
        write_atomic(path, json.dumps(asdict(self), indent=2, sort_keys=True).encode())
        return path

    @classmethod
    def load(cls, database_path: str | Path) -> Calibration:
        """The database's calibration, or the uncalibrated default when it has none."""
        path = Path(database_path) / CALIBRATION_FILE
        if not path.is_file():
            return cls()
        try:
            values = json.loads(path.read_text())
            values["coefficients"] = tuple(values["coefficients"])
            return cls(**values)
        except (json.JSONDecodeError, KeyError, TypeError) as error:
            raise DatabaseError(f"{path}: not a pose calibration ({error}); rerun `lidarplace calibrate`") from None


@dataclass(frozen=True)
class Candidate:
    match: Match
    registration: Registration
    confidence: float
    verified: bool

    @property
    def world_T_query(self) -> np.ndarray | None:
        pose = self.match.place.pose
        return None if pose is None else pose @ self.registration.place_T_query


@dataclass(frozen=True)
class Verification:
    candidates: list[Candidate]
    calibrated: bool
    seeded: int = 0  # the last `seeded` candidates are places found near the APR pose, not retrieved ones

    @property
    def best(self) -> Candidate | None:
        """The verified candidate with the highest confidence, if any verified."""
        verified = [c for c in self.candidates if c.verified]
        return max(verified, key=lambda c: c.confidence) if verified else None


def verify(query: np.ndarray, matches: list[Match], scans: PlaceScans, calibration: Calibration = Calibration(),
           config: RegistrationConfig = RegistrationConfig(), prior_yaws: list[float | None] | None = None
           ) -> Verification:
    """Register the query against each matched place and judge each registration.
    `prior_yaws` (one per match, e.g. from an APR pose) is used where the match carries no yaw."""
    if prior_yaws is not None and len(prior_yaws) != len(matches):
        raise VerificationError(f"{len(prior_yaws)} prior yaws for {len(matches)} matches; expected one each")
    query = downsample(as_cloud(query, "query cloud"), scans.voxel_size or DEFAULT_VOXEL)
    candidates = []
    for i, match in enumerate(matches):
        yaw = match.yaw if match.yaw is not None else (prior_yaws[i] if prior_yaws is not None else None)
        registration = register(query, scans.load(match.place), yaw, config)
        confidence = calibration.confidence(registration, match.distance, config)
        candidates.append(Candidate(match, registration, confidence, confidence >= calibration.confidence_threshold))
    return Verification(candidates, calibration.calibrated)
