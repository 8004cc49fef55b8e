"""A query's answer as the service sends it (and `lidarplace locate` prints it): `Located` in the `QueryResult`
schema."""

from __future__ import annotations

import math

import numpy as np

from lidarplace.localisation.locate import Located
from lidarplace.localisation.verify import Candidate
from lidarplace.service.schemas import BestPose, Match, PoseEstimate, PoseEstimates, QueryResult, Verification


def pose_list(pose: np.ndarray | None) -> list[list[float]] | None:
    return None if pose is None else np.asarray(pose, dtype=float).tolist()


def query_result(database: str, points: np.ndarray, located: Located, timings_ms: dict,
                 preview: int = 0) -> QueryResult:
    """The answer to a query of `points` against the database named `database`; `preview`: also the sensor-frame
    x, y of that many of its points, evenly drawn."""
    checked = {candidate.match.id: candidate for candidate in located.verification.candidates}
    matches = [
        Match(rank=rank, id=m.place.id, session=m.place.session, frame=m.place.frame, timestamp=m.place.timestamp,
              pose=pose_list(m.place.pose), source=m.place.source, score=m.score, distance=m.distance,
              yaw_deg=None if m.yaw is None else math.degrees(m.yaw),
              verification=_verification(checked.get(m.place.id)))
        for rank, m in enumerate(located.matches, start=1)
    ]
    drawn = points[::max(1, -(-len(points) // preview)), :2].round(2).tolist() if preview else None
    return QueryResult(database=database, points=len(points), matches=matches, ranked_by=located.ranked_by,
                       pose_estimates=PoseEstimates(best=_best(located), verified=_verified(located),
                                                    apr=_apr(located)),
                       timings_ms=timings_ms, preview=drawn)


def _best(located: Located) -> BestPose | None:
    if located.pose is None:
        return None
    if located.pose_source == "apr":
        method, reference = _apr(located).method, None
    else:
        method = "registration, " + ("the database's calibration" if located.verification.calibrated
                                     else "the default confidence model")
        reference = located.verification.best.match.id
    return BestPose(pose=pose_list(located.pose), source=located.pose_source, confidence=located.confidence,
                    calibrated=located.calibrated, method=method, reference_id=reference)


def _verified(located: Located) -> PoseEstimate | None:
    best = located.verification.best
    if best is None or best.world_T_query is None:
        return None
    method = "registration, " + ("calibrated" if located.verification.calibrated else "uncalibrated fitness and peak")
    if located.pose_source == "verified_near_apr":
        method = f"{method}, against a place near the APR pose"
    return PoseEstimate(pose=pose_list(best.world_T_query), confidence=best.confidence, method=method,
                        reference_id=best.match.id)


def _apr(located: Located) -> PoseEstimate | None:
    if located.apr_pose is None:
        return None
    window = f", window of {located.apr_scans} scans" if located.apr_scans > 1 else ""
    return PoseEstimate(pose=pose_list(located.apr_pose), confidence=located.apr_confidence,
                        method=f"{located.apr_method}{window}, "
                               f"{'calibrated' if located.apr_calibrated else 'uncalibrated'}")


def _verification(candidate: Candidate | None) -> Verification | None:
    if candidate is None:
        return None
    registration = candidate.registration
    return Verification(confidence=candidate.confidence, verified=candidate.verified, fitness=registration.fitness,
                        peak=registration.peak, inlier_rmse_m=registration.inlier_rmse,
                        world_T_query=pose_list(candidate.world_T_query))
