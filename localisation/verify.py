"""Verification of retrieved places by registration: the query's relative and world pose, and a confidence.

For each candidate place the query scan is registered onto the place's scan (both voxel-downsampled):
1. initial yaw: the one the encoder's re-ranking reported (ScanContext's column shift), else ScanContext's
   shift computed here on the two clouds, else a given prior (an APR estimate);
2. coarse-to-fine ICP over `voxel_sizes`, the correspondence distance `distance_factor` voxels at each level:
   small_gicp's generalised ICP (its voxel-grid sampling, KD-trees and covariances, on `threads` threads) or
   open3d's generalised ICP or point-to-plane;
3. the same for every method, on the two clouds as given: fitness (share of query points with a place point
   within `fitness_distance`), inlier RMSE and the 6x6 information matrix of those correspondences.

The result is place_T_query (maps query points into the place's sensor frame); the query's world pose is
world_T_place @ place_T_query. Conventions: yaw = atan2(R[1, 0], R[0, 0]) of place_T_query, which matches
ScanContext's candidate_R_query = Rz(yaw).

Confidence: a logistic model of (fitness, inlier RMSE / fitness distance, descriptor distance) fitted by
`lidarplace.localisation.calibrate` on a sequence with ground truth; a candidate is verified when its confidence
reaches the calibrated threshold. Every candidate also carries a `probability` that its pose is within 2 m and
5 deg of the truth: the calibrated confidence, or without a calibration DEFAULT_CONFIDENCE, a logistic model of
fitness, peak and inlier RMSE (none of them the encoder's) fitted on simulated worlds of four sensors. Without a
calibration (say so: `calibrated` is False in every result) a candidate is verified when its fitness reaches
UNCALIBRATED_FITNESS or, with a fitness of at least PEAK_MIN_FITNESS, its peak UNCALIBRATED_PEAK, and its
probability reaches DEFAULT_MIN_PROBABILITY; the confidence is the larger of the fitness and the peak scaled to
the same threshold. The peak is the share of the fitness lost when the aligned query (PEAK_POINTS of its
points, evenly strided) moves PEAK_SHIFT metres along the place's x or y (the mean of the four moves): a right
alignment is a sharp peak, a wrong place where little but the ground agrees is flat. Fitness alone follows the
sensor's density: a 16-beam sensor's right alignments score 0.25-0.9, a 64-beam sensor's wrong ones up to 0.58
(`benchmarks/verification_peak.py`).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import open3d as o3d
import small_gicp
from pydantic import Field, model_validator

from lidarplace.config import Config
from lidarplace.files import write_atomic
from lidarplace.index.database import Match
from lidarplace.index.errors import DatabaseError
from lidarplace.localisation.place_scans import DEFAULT_VOXEL, PlaceScans, downsample
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.cloud import as_cloud

CALIBRATION_FILE = "pose_calibration.json"
UNCALIBRATED_FITNESS, UNCALIBRATED_PEAK = 0.6, 0.5
PEAK_SHIFT = 2.0  # metres
PEAK_POINTS = 4000  # query points the moved alignments are scored on (a sample: the full cloud is slower)
PEAK_MIN_FITNESS = 0.2  # the peak is a ratio: on a few inliers it means nothing
# P(a registration's world pose is within 2 m and 5 deg of the truth) without a database calibration: a logistic
# model of confidence_features, (intercept, fitness, peak, inlier RMSE / fitness distance), fitted and checked by
# benchmarks/registration_confidence.py on simulated worlds of four sensors (docs/pose.md)
DEFAULT_CONFIDENCE = (-9.682, 5.938, 20.462, 5.369)
# without a calibration, a candidate that passes the fitness/peak rule is verified where DEFAULT_CONFIDENCE also
# finds it more likely right than wrong (the same script measured it)
DEFAULT_MIN_PROBABILITY = 0.5
# "gicp" and "point-to-plane" are open3d's; each method's coarse-to-fine voxels (m) unless a config gives others
VOXEL_SIZES = {"small-gicp": (2.0, 1.0), "gicp": (1.0, 0.5, 0.25), "point-to-plane": (1.0, 0.5, 0.25)}
METHODS = tuple(VOXEL_SIZES)
COVARIANCE_NEIGHBOURS = 10  # small_gicp's default; more neighbours cost time and barely move the poses
_registration = o3d.pipelines.registration


class VerificationError(ValueError):
    """A registration or verification that cannot run as asked; the message says what was expected."""


class RegistrationConfig(Config):
    """How a query is registered onto a place's scan (the module's docstring); `lidarplace config show registration`."""

    error: ClassVar[type[Exception]] = VerificationError

    voxel_sizes: tuple[float, ...] | None = Field(
        None, description="metres, coarse to fine, of the ICP levels; none: the method's own (VOXEL_SIZES)")
    distance_factor: float = Field(3.0, description="correspondence distance of a level, in its voxels")
    iterations: int = Field(30, description="ICP iterations per level")
    method: str = Field("small-gicp", description=f"ICP method, one of {', '.join(METHODS)}")
    fitness_distance: float = Field(0.5, description="metres: a query point with a place point this close is "
                                                     "an inlier of the fitness")
    yaw_hypotheses: int = Field(1, description="initial yaws tried at the coarsest level: the given one and evenly "
                                               "spaced turns from it; the fittest goes on")
    # one, because its threads spin while they wait: where the other core is busy, two took 5 to 6 times as long
    # (docs/pose.md)
    threads: int = Field(1, description="threads of small_gicp and of the quality measure (open3d takes OpenMP's "
                                        "default, all cores)")

    @model_validator(mode="before")
    @classmethod
    def _method_sizes(cls, values: Any) -> Any:
        if isinstance(values, dict):
            method = values.get("method", "small-gicp")
            if method not in METHODS:
                raise VerificationError(f"unknown ICP method {method!r}; expected one of {', '.join(METHODS)}")
            if values.get("voxel_sizes") is None:
                values = {**values, "voxel_sizes": VOXEL_SIZES[method]}
        return values

    @model_validator(mode="after")
    def _check(self) -> RegistrationConfig:
        if not self.voxel_sizes or any(not v > 0 for v in self.voxel_sizes):
            raise VerificationError(f"voxel_sizes must be positive metres, got {self.voxel_sizes}")
        if not self.distance_factor > 0 or not self.fitness_distance > 0 or self.iterations < 1 \
                or self.yaw_hypotheses < 1 or self.threads < 1:
            raise VerificationError("distance_factor, fitness_distance, iterations, yaw_hypotheses and threads "
                                    "must be positive")
        return self


@dataclass(frozen=True)
class Registration:
    place_T_query: np.ndarray  # 4x4
    fitness: float
    inlier_rmse: float
    initial_yaw: float
    information: np.ndarray  # 6x6, open3d order (rotation x y z, translation x y z)
    peak: float  # share of the fitness lost PEAK_SHIFT metres off the alignment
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


def _check_sizes(voxel: float, query_points: int, place_points: int) -> None:
    if query_points < 10 or place_points < 10:
        raise VerificationError(
            f"too few points to register at voxel {voxel} m ({query_points} query, {place_points} place); "
            "expected at least 10 each"
        )


def _open3d_cloud(points: np.ndarray, voxel: float) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3.0 * voxel, max_nn=30))
    return cloud


def _open3d_icp(query: QueryRegistration, place: np.ndarray, yaws: np.ndarray, config: RegistrationConfig
                ) -> np.ndarray:
    if config.method == "gicp":
        estimation = _registration.TransformationEstimationForGeneralizedICP()
        icp = _registration.registration_generalized_icp
    else:
        estimation = _registration.TransformationEstimationPointToPlane()
        icp = _registration.registration_icp
    criteria = _registration.ICPConvergenceCriteria(max_iteration=config.iterations)
    starts = [yaw_matrix(yaw) for yaw in yaws]
    for voxel in config.voxel_sizes:
        source, target = query.cloud(voxel), _open3d_cloud(place, voxel)
        _check_sizes(voxel, len(source.points), len(target.points))
        results = [icp(source, target, config.distance_factor * voxel, start, estimation, criteria)
                   for start in starts]
        starts = [max(results, key=lambda result: result.fitness).transformation]
    return np.asarray(starts[0])


def _small_gicp_cloud(points: np.ndarray, voxel: float, threads: int
                      ) -> tuple[small_gicp.PointCloud, small_gicp.KdTree]:
    # sampled on one thread: small_gicp's parallel sampling keeps a slightly different set of points each run
    cloud = small_gicp.voxelgrid_sampling(points, voxel)
    tree = small_gicp.KdTree(cloud, threads)
    small_gicp.estimate_covariances(cloud, tree, COVARIANCE_NEIGHBOURS, threads)
    return cloud, tree


def _small_gicp_icp(query: QueryRegistration, place: np.ndarray, yaws: np.ndarray, config: RegistrationConfig
                    ) -> np.ndarray:
    starts = [yaw_matrix(yaw) for yaw in yaws]
    for voxel in config.voxel_sizes:
        source = query.cloud(voxel)
        target, target_tree = _small_gicp_cloud(place, voxel, config.threads)
        _check_sizes(voxel, source.size(), target.size())
        results = [small_gicp.align(target, source, target_tree, start, "GICP",
                                    max_correspondence_distance=config.distance_factor * voxel,
                                    num_threads=config.threads, max_iterations=config.iterations)
                   for start in starts]
        starts = [max(results, key=lambda result: result.num_inliers).T_target_source]
    return starts[0]


def _inlier_distances(tree: small_gicp.KdTree, query: np.ndarray, place_T_query: np.ndarray,
                      threads: int) -> tuple[np.ndarray, np.ndarray]:
    moved = query @ place_T_query[:3, :3].T + place_T_query[:3, 3]
    nearest, squared = tree.batch_knn_search(moved, 1, threads)
    return nearest[:, 0], squared[:, 0]


def registration_quality(query: np.ndarray, place: np.ndarray, place_T_query: np.ndarray, distance: float,
                         threads: int = 1) -> tuple[float, float, np.ndarray, float]:
    """Fitness (share of query points with a place point within `distance` once moved by place_T_query), the
    RMSE of those pairs, their 6x6 information matrix as open3d's get_information_matrix_from_point_clouds
    gives it (the sum of G^T G over the pairs' place points p, G = [-[p]x | I], rotation x y z, translation),
    and the peak (module notes)."""
    query, place = np.asarray(query[:, :3], np.float64), np.asarray(place[:, :3], np.float64)
    tree = small_gicp.KdTree(place, threads)
    nearest, squared = _inlier_distances(tree, query, place_T_query, threads)
    inliers = squared <= distance**2
    if not inliers.any():
        return 0.0, 0.0, np.zeros((6, 6)), 0.0
    pairs = place[nearest[inliers].astype(np.int64)]
    x, y, z = pairs.sum(axis=0)
    information = np.zeros((6, 6))
    information[:3, :3] = np.sum(pairs**2) * np.eye(3) - pairs.T @ pairs
    information[:3, 3:] = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]
    information[3:, :3] = information[:3, 3:].T
    information[3:, 3:] = len(pairs) * np.eye(3)
    stride = -(-len(query) // PEAK_POINTS)
    sample, shifted = query[::stride], []
    for shift in ((PEAK_SHIFT, 0.0), (-PEAK_SHIFT, 0.0), (0.0, PEAK_SHIFT), (0.0, -PEAK_SHIFT)):
        moved = place_T_query.copy()
        moved[:2, 3] += shift
        shifted.append(np.mean(_inlier_distances(tree, sample, moved, threads)[1] <= distance**2))
    peak = 1.0 - np.mean(shifted) / max(inliers[::stride].mean(), 1e-9)
    return float(inliers.mean()), float(np.sqrt(squared[inliers].mean())), information, float(peak)


class QueryRegistration:
    """One query cloud registered onto places: its sampled clouds (and their covariances) at each voxel size are
    built on the first place and reused for the others."""

    def __init__(self, query: np.ndarray, config: RegistrationConfig = RegistrationConfig()):
        self.points = np.asarray(as_cloud(query, "query cloud")[:, :3], np.float64)
        self.config = config
        self._clouds = {}

    def cloud(self, voxel: float):
        """The query sampled at `voxel`, as the configured method's ICP takes it."""
        if voxel not in self._clouds:
            self._clouds[voxel] = (_small_gicp_cloud(self.points, voxel, self.config.threads)[0]
                                   if self.config.method == "small-gicp" else _open3d_cloud(self.points, voxel))
        return self._clouds[voxel]

    def onto(self, place: np.ndarray, initial_yaw: float | None = None) -> Registration:
        """Register onto the place cloud (both sensor frames): place_T_query and its quality."""
        place = np.asarray(as_cloud(place, "place cloud")[:, :3], np.float64)
        config = self.config
        start = time.perf_counter()
        if initial_yaw is None:
            initial_yaw = scancontext_yaw(self.points, place)
        yaws = initial_yaw + 2.0 * np.pi * np.arange(config.yaw_hypotheses) / config.yaw_hypotheses
        icp = _small_gicp_icp if config.method == "small-gicp" else _open3d_icp
        transform = icp(self, place, yaws, config)
        fitness, rmse, information, peak = registration_quality(self.points, place, transform,
                                                                config.fitness_distance, config.threads)
        return Registration(place_T_query=transform, fitness=fitness, inlier_rmse=rmse,
                            initial_yaw=float(initial_yaw), information=information, peak=peak,
                            seconds=time.perf_counter() - start)


def register(query: np.ndarray, place: np.ndarray, initial_yaw: float | None = None,
             config: RegistrationConfig = RegistrationConfig()) -> Registration:
    """Register the query cloud onto the place cloud (both sensor frames): place_T_query and its quality."""
    return QueryRegistration(query, config).onto(place, initial_yaw)


def confidence_features(registration: Registration, config: RegistrationConfig = RegistrationConfig()
                        ) -> tuple[float, float, float]:
    """What DEFAULT_CONFIDENCE weighs: fitness, peak and inlier RMSE / fitness distance, none of them the encoder's."""
    return registration.fitness, registration.peak, registration.inlier_rmse / config.fitness_distance


def _logistic(score: float) -> float:
    return float(1.0 / (1.0 + np.exp(-score)))


def default_probability(features) -> float:
    """P(within 2 m and 5 deg) of a registration's pose from its `confidence_features`, by DEFAULT_CONFIDENCE."""
    intercept, *weights = DEFAULT_CONFIDENCE
    return _logistic(intercept + float(np.dot(weights, features)))


def uncalibrated_confidence(fitness: float, peak: float) -> float:
    """The fitness, or the peak scaled to the fitness's threshold where it is larger (module notes)."""
    if fitness < PEAK_MIN_FITNESS:
        return fitness
    return max(fitness, peak * UNCALIBRATED_FITNESS / UNCALIBRATED_PEAK)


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
        """The score a candidate is verified by (>= confidence_threshold): the calibrated probability, or without
        a calibration `uncalibrated_confidence`."""
        if not self.calibrated:
            return uncalibrated_confidence(registration.fitness, registration.peak)
        features = np.array([registration.fitness, registration.inlier_rmse / config.fitness_distance,
                             descriptor_distance])
        return _logistic(features @ np.asarray(self.coefficients) + self.intercept)

    def verifies(self, confidence: float, probability: float) -> bool:
        """Whether a candidate of this `confidence` and `probability` is verified: the confidence reaches the
        threshold, and without a calibration the probability DEFAULT_MIN_PROBABILITY too."""
        return confidence >= self.confidence_threshold and (self.calibrated or probability >= DEFAULT_MIN_PROBABILITY)

    def probability(self, registration: Registration, descriptor_distance: float,
                    config: RegistrationConfig = RegistrationConfig()) -> float:
        """P(the registration's pose is within 2 m and 5 deg of the truth): the database's calibrated model where
        it has one, else DEFAULT_CONFIDENCE."""
        if self.calibrated:
            return self.confidence(registration, descriptor_distance, config)
        return default_probability(confidence_features(registration, config))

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
    confidence: float  # the score it was verified by (Calibration.confidence)
    verified: bool
    probability: float  # P(world_T_query within 2 m and 5 deg), Calibration.probability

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
           config: RegistrationConfig = RegistrationConfig(), prior_yaws: list[float | None] | None = None,
           until_verified: bool = False) -> Verification:
    """Register the query against each matched place in order and judge each registration; with `until_verified`,
    stop after the first that verifies. `prior_yaws` (one per match, e.g. from an APR pose) is used where the match
    carries no yaw."""
    if prior_yaws is not None and len(prior_yaws) != len(matches):
        raise VerificationError(f"{len(prior_yaws)} prior yaws for {len(matches)} matches; expected one each")
    if not matches:
        return Verification([], calibration.calibrated)
    query = QueryRegistration(downsample(query, scans.voxel_size or DEFAULT_VOXEL), config)
    candidates = []
    for i, match in enumerate(matches):
        yaw = match.yaw if match.yaw is not None else (prior_yaws[i] if prior_yaws is not None else None)
        registration = query.onto(scans.load(match.place), yaw)
        confidence = calibration.confidence(registration, match.distance, config)
        probability = calibration.probability(registration, match.distance, config)
        candidates.append(Candidate(match, registration, confidence, calibration.verifies(confidence, probability),
                                    probability))
        if until_verified and candidates[-1].verified:
            break
    return Verification(candidates, calibration.calibrated)
