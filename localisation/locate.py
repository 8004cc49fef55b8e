"""A pose for a query scan: retrieve places, verify the top candidates by registration, fall back to APR.

`locate` answers one scan; `locate_sequence` answers every frame of a sequence (what calibration and the
pose evaluation run on). A pose model is any object with `predict(points) -> (world_T_query, confidence)`
(`lidarplace.models.apr.PoseRegressor`). Where no retrieved place verifies and there is an APR pose, the places
within `APR_SEARCH_RADIUS` of it are searched and the best of them registered from it; a query that nothing
verifies gets the APR pose itself, and without a pose model no pose.

`Located.pose_source` says where the pose came from: "verified" (registration against a retrieved place),
"verified_near_apr" (registration against a place found near the APR pose), "apr" or "none".

Once a registration verifies the pose, the answer's places are the `k` nearest that pose (`Located.ranked_by`
"pose", else "descriptor") among the retrieved ones and the best-ranked POSE_NEIGHBOURS within
POSE_NEIGHBOURHOOD of it: on a revisit in another lane a descriptor finds the stretch of road but ranks frames
a few metres along it first, and the nearest frame is often not among its candidates at all, while the
registered pose is within centimetres (docs/experiments/2026-12-23-lateral-revisits.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from lidarplace.index.database import Match, PlaceDatabase
from lidarplace.index.errors import DatabaseError
from lidarplace.index.store import PlaceFilter
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.localisation.verify import Calibration, RegistrationConfig, Verification, verify
from lidarplace.models.apr_config import AprError
from lidarplace.models.encoder import Description, Encoder, EncoderError, encoder_from_identity
from lidarplace.models.scene_coordinates import check_window_size
from lidarplace.scans.poses import PoseFileError, check_poses
from lidarplace.scans.sequence import Sequence

APR_SEARCH_RADIUS = 10.0  # metres around the APR position searched when no retrieved place verifies
APR_SEEDED = 2  # places near the APR pose registered
POSE_NEIGHBOURHOOD = 5.0  # metres (2-D) around a verified pose whose places join the answer
POSE_NEIGHBOURS = 20  # of those, the best-ranked that can
POSE_METHODS = ("apr-bica", "scene-coordinates")  # the `method` of each kind of pose model


class PoseModel(Protocol):
    method: str  # what answers: "scene-coordinates" or "apr-bica"
    calibrated: bool  # whether predict's confidence is a calibrated probability
    place_hash: str | None  # config hash of the encoder whose descriptor predict can take, if any

    def predict(self, points: np.ndarray, place: np.ndarray | None = None) -> tuple[np.ndarray, float]: ...


@dataclass(frozen=True)
class Located:
    matches: list[Match]
    verification: Verification
    pose: np.ndarray | None  # world_T_query: from the best verified candidate, else the APR pose
    pose_source: str  # "verified", "verified_near_apr", "apr" or "none"
    confidence: float
    apr_pose: np.ndarray | None = None
    apr_confidence: float | None = None
    apr_calibrated: bool = False
    apr_method: str | None = None
    seconds: dict = field(default_factory=dict)  # describe, search, registration, apr
    apr_scans: int = 0  # scans the APR pose came from: 1, or a window's
    retrieved: list[Match] = field(default_factory=list)  # the places as the descriptor ranked them

    @property
    def ranked_by(self) -> str:
        """The order of `matches`: "pose" (nearest the verified pose first) where one verified, else "descriptor"."""
        return "pose" if self.pose_source.startswith("verified") else "descriptor"


def check_pose_model_fits(database: PlaceDatabase, pose_model) -> None:
    """Refuse an APR trained on another map: most of the database's places must lie within the map box its
    pose normalisation was fitted on (the mean plus or minus the largest deviation, with 20% to spare)."""
    positions = database.positions()
    if not len(positions):
        return
    mean, scale = np.asarray(pose_model.normalisation.mean[:2]), pose_model.normalisation.scale
    inside = np.all(np.abs(positions - mean) <= 1.2 * scale, axis=1).mean()
    if inside < 0.5:
        centre = np.median(positions, axis=0)
        raise DatabaseError(
            f"{database.path}: the pose model was trained on a map around ({mean[0]:.0f}, {mean[1]:.0f}) within "
            f"{scale:.0f} m, but {1 - inside:.0%} of the database's places lie outside it (around ({centre[0]:.0f}, "
            f"{centre[1]:.0f})); expected the pose model trained for this database's map")


def database_encoder(database: PlaceDatabase, options: dict | None = None) -> Encoder:
    """The encoder that built the database, from `options` (e.g. the checkpoint it was built with) or else
    from its manifest, checked against the manifest's config hash."""
    try:
        return encoder_from_identity(database.manifest["encoder"], options or None)
    except EncoderError as error:
        raise DatabaseError(f"{database.path}: {error}; pass the options it was built with, e.g. "
                            "--encoder-option checkpoint=FOLDER") from None


def check_window(pose_model: PoseModel | None, scans: int, times: np.ndarray | None = None) -> None:
    """Refuse a window of `scans` scans that the pose model cannot take (none, or one without a window), or
    whose `times` (seconds, one per scan, if the client sent them) are not oldest first with the query last."""
    if pose_model is None:
        raise AprError("the database has no pose model: earlier scans are for one with a window; send the query "
                       "scan alone")
    check_window_size(getattr(pose_model, "window", None), scans, pose_model.method)
    if times is None:
        return
    times = np.asarray(times, np.float64)
    if times.shape != (scans,) or not np.isfinite(times).all():
        raise AprError(f"expected one finite time per scan of the window ({scans}, oldest first, the query's last), "
                       f"got {times.tolist() if times.size <= scans + 2 else f'an array of shape {times.shape}'}")
    backwards = np.flatnonzero(np.diff(times) <= 0)
    if len(backwards):
        i = int(backwards[0])
        raise AprError(f"the window's scans are out of time order: scan {i + 2} at {times[i + 1]:.6f} s is not after "
                       f"scan {i + 1} at {times[i]:.6f} s; expected the earlier scans oldest first and the query last")


def check_pose_method(pose_model: PoseModel | None, wanted: str | None) -> None:
    """Refuse a request for a pose from a kind of model (`wanted`, one of POSE_METHODS) that the database's is not."""
    if wanted is None or (pose_model is not None and pose_model.method == wanted):
        return
    if wanted not in POSE_METHODS:
        raise AprError(f"unknown pose method {wanted!r}; expected one of {', '.join(POSE_METHODS)}")
    have = "the database has no pose model" if pose_model is None else \
        f"the database's pose model is {pose_model.method}"
    raise AprError(f"the request asks for pose method {wanted}, but {have}")


def window_poses(odometry: np.ndarray, scans: int) -> np.ndarray:
    """(K, 4, 4): each scan of a window in the newest one's frame, from their poses in any one frame (newest last)."""
    odometry = np.asarray(odometry, np.float64)
    if odometry.shape != (scans, 4, 4):
        raise AprError(f"expected one 4x4 pose per scan of the window ({scans}, newest last), got an array of "
                       f"shape {odometry.shape}")
    try:
        check_poses(odometry, "odometry")
    except PoseFileError as error:
        raise AprError(str(error)) from None
    if np.abs(odometry[:, 3] - [0, 0, 0, 1]).max() > 1e-9:
        raise AprError("odometry: a pose's last row is not 0 0 0 1")
    return np.linalg.inv(odometry[-1]) @ odometry


def locate(database: PlaceDatabase, encoder: Encoder, points: np.ndarray, k: int = 5, verify_top: int = 3,
           scans: PlaceScans | None = None, calibration: Calibration | None = None,
           config: RegistrationConfig = RegistrationConfig(), pose_model: PoseModel | None = None,
           where: PlaceFilter | None = None, description: Description | None = None,
           earlier: list[np.ndarray] = (), odometry: np.ndarray | None = None, times: np.ndarray | None = None
           ) -> Located:
    """Top-`k` places of a scan, the first `verify_top` of them registered, and the query's pose; with
    `description`, the encoder's description of `points` computed already. `earlier`: scans of the same drive
    before this one (oldest first) for a pose model with a window, with `odometry`, the (K, 4, 4) poses of all
    of them and this one last, in any one frame, and optionally their `times` (s), checked for their order."""
    if int(verify_top) != verify_top or not 0 <= verify_top <= k:
        raise DatabaseError(f"verify_top must be an integer in [0, k={k}], got {verify_top}")
    if len(earlier):
        check_window(pose_model, len(earlier) + 1, times)
        if odometry is None:
            raise AprError("earlier scans need their poses: odometry, one pose per scan (newest last) in any one frame")
        newest_T_scans = window_poses(odometry, len(earlier) + 1)
    scans = scans or PlaceScans(database.path)
    calibration = calibration or Calibration.load(database.path)
    seconds = {}
    start = time.perf_counter()
    if description is None:
        description = encoder.describe(points)
    seconds["describe"] = time.perf_counter() - start
    start = time.perf_counter()
    matches = database.search_descriptions(encoder, [description], k=k, where=where)[0]
    seconds["search"] = time.perf_counter() - start
    apr_pose, apr_confidence, prior_yaws = None, None, None
    if pose_model is not None:
        start = time.perf_counter()
        # the database's encoder (checked against its manifest by the search) made the place descriptor the pose
        # model takes: no need to compute it again
        place = description.vector if pose_model.place_hash == database.manifest["encoder"]["config_hash"] else None
        if len(earlier):
            apr_pose, apr_confidence = pose_model.predict_window([*earlier, points], newest_T_scans, place)
        else:
            apr_pose, apr_confidence = pose_model.predict(points, place)
        seconds["apr"] = time.perf_counter() - start
        prior_yaws = [_relative_yaw(match, apr_pose) for match in matches[:verify_top]]
    start = time.perf_counter()
    verification = verify(points, matches[:verify_top], scans, calibration, config, prior_yaws)
    seconds["registration"] = time.perf_counter() - start
    best, source = verification.best, "verified"
    if best is None and apr_pose is not None and verify_top > 0:
        start = time.perf_counter()
        near = _near_apr(database, encoder, description, apr_pose, where, {m.id for m in matches[:verify_top]})
        seeded = verify(points, near, scans, calibration, config, [_relative_yaw(m, apr_pose) for m in near])
        seconds["registration_near_apr"] = time.perf_counter() - start
        verification = replace(verification, candidates=verification.candidates + seeded.candidates,
                               seeded=len(seeded.candidates))
        best, source = seeded.best, "verified_near_apr"
    retrieved = matches
    if best is not None and best.world_T_query is not None:
        pose, confidence = best.world_T_query, best.confidence
        start = time.perf_counter()
        nearby = _places_near(database, encoder, description, pose, POSE_NEIGHBOURHOOD, POSE_NEIGHBOURS, where)
        seconds["search"] += time.perf_counter() - start
        known = {match.id for match in matches}
        matches = nearest_first(matches + [m for m in nearby if m.id not in known], pose)[:k]
    elif apr_pose is not None:
        pose, source, confidence = apr_pose, "apr", float(apr_confidence)
    else:
        pose, source, confidence = None, "none", 0.0
    calibrated = pose_model is not None and (pose_model.window.confidence.calibrated if len(earlier)
                                             else pose_model.calibrated)
    return Located(matches, verification, pose, source, confidence, apr_pose, apr_confidence, calibrated,
                   pose_model and pose_model.method, seconds, len(earlier) + 1 if pose_model is not None else 0,
                   retrieved)


def nearest_first(matches: list[Match], world_T_query: np.ndarray) -> list[Match]:
    """The matches ordered by their place's distance to the query's position (3-D), ties and places without a
    pose (last) in their order."""
    def metres(match: Match) -> float:
        pose = match.place.pose
        return np.inf if pose is None else float(np.linalg.norm(pose[:3, 3] - world_T_query[:3, 3]))

    return sorted(matches, key=metres)


def _places_near(database: PlaceDatabase, encoder: Encoder, description, pose: np.ndarray, radius: float,
                 count: int, where: PlaceFilter | None) -> list[Match]:
    """The `count` best-ranked places within `radius` (2-D) of a pose; a `near` of `where` gives way to it."""
    around = replace(where or PlaceFilter(), near=(float(pose[0, 3]), float(pose[1, 3])), radius=radius)
    return database.search_descriptions(encoder, [description], k=count, where=around)[0]


def _near_apr(database: PlaceDatabase, encoder: Encoder, description, apr_pose: np.ndarray,
              where: PlaceFilter | None, registered: set[int]) -> list[Match]:
    """The best-ranked places within APR_SEARCH_RADIUS of the APR position not registered yet."""
    found = _places_near(database, encoder, description, apr_pose, APR_SEARCH_RADIUS, APR_SEEDED + len(registered),
                         where)
    return [match for match in found if match.id not in registered][:APR_SEEDED]


def _relative_yaw(match: Match, world_T_query: np.ndarray) -> float | None:
    if match.place.pose is None:
        return None
    relative = np.linalg.inv(match.place.pose) @ world_T_query
    return float(np.arctan2(relative[1, 0], relative[0, 0]))


def locate_sequence(database: PlaceDatabase, encoder: Encoder, sequence: Sequence, frames: list[int] | None = None,
                    progress: Callable[[int, int], None] | None = None, **options) -> list[Located]:
    """`locate` for each of `frames` (default: all) of a sequence; places of the sequence's own session
    are left out, so a session is never matched against itself."""
    frames = list(range(len(sequence))) if frames is None else list(frames)
    others = [session for session in database.sessions() if session != sequence.name]
    if not others:
        raise DatabaseError(f"{database.path}: holds no session other than {sequence.name!r}; "
                            "expected places of another session to locate against")
    where = PlaceFilter(sessions=others)
    located = []
    for done, frame in enumerate(frames, 1):
        located.append(locate(database, encoder, sequence.read(frame).points, where=where, **options))
        if progress is not None:
            progress(done, len(frames))
    return located


def _pose_list(pose):
    return None if pose is None else np.round(pose, 6).tolist()


def _place_json(rank: int | None, match: Match, candidate) -> dict:
    """A place of `located_json`, with its registration where it was registered."""
    entry = {"rank": rank, "id": match.id, "session": match.place.session, "frame": match.place.frame,
             "distance": round(match.distance, 6), "pose": _pose_list(match.place.pose)}
    if candidate is not None:
        registration = candidate.registration
        entry["verification"] = {
            "place_T_query": _pose_list(registration.place_T_query),
            "yaw_deg": round(float(np.degrees(registration.yaw)), 3),
            "translation_m": round(registration.translation, 4), "fitness": round(registration.fitness, 4),
            "peak": round(registration.peak, 4),
            "inlier_rmse_m": round(registration.inlier_rmse, 4), "confidence": round(candidate.confidence, 4),
            "verified": candidate.verified, "world_T_query": _pose_list(candidate.world_T_query)}
    return entry


def located_json(located: Located) -> dict:
    """What `lidarplace locate` prints: places (those found near the APR pose marked `near_apr`), verified
    poses with confidences, the chosen pose."""
    candidates = {c.match.id: c for c in located.verification.candidates}
    near_apr = located.verification.candidates[len(located.verification.candidates) - located.verification.seeded:]
    places = [_place_json(rank, match, candidates.get(match.id)) for rank, match in enumerate(located.matches, 1)]
    places += [{**_place_json(None, candidate.match, candidate), "near_apr": True} for candidate in near_apr]
    return {"places": places, "ranked_by": located.ranked_by, "pose": _pose_list(located.pose),
            "pose_source": located.pose_source,
            "confidence": round(located.confidence, 4), "calibrated": located.verification.calibrated,
            "apr": None if located.apr_pose is None else
            {"pose": _pose_list(located.apr_pose), "confidence": round(float(located.apr_confidence), 4),
             "calibrated": located.apr_calibrated, "method": located.apr_method, "scans": located.apr_scans},
            "seconds": {key: round(value, 4) for key, value in located.seconds.items()}}
