"""Thresholds that reach a requested precision on a sequence with ground truth, stored in the database.

A fixed threshold does not carry across sensors and places, so both are chosen on data:
- the descriptor-distance threshold: the largest top-1 distance at which "the top-1 place lies within
  `positive_radius` of the query" holds with the target precision;
- the verification model and threshold: a logistic model of (fitness, inlier RMSE, descriptor distance) over
  every registered candidate, labelled correct when the world pose it gives is within `max_position_error`
  and `max_rotation_error` of the ground truth; the threshold is the lowest confidence at which the accepted
  candidates reach the target precision (the highest recall that does).

Retrieval on a session that revisits the map everywhere gives few wrong candidates, so each query is also
registered against its hardest negative: the best-ranked retrieved place at least `negative_distance` away
under the ground truth (the wrong place the descriptor finds most alike).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from sklearn.linear_model import LogisticRegression

from lidarplace.index.database import PlaceDatabase
from lidarplace.localisation.locate import LocaliseConfig, Localiser, Located, database_encoder
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.localisation.verify import Calibration, RegistrationConfig, Verification, verify
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.sequence import Sequence, open_sequence


class CalibrationError(ValueError):
    """Calibration data that cannot give a threshold; the message says what was missing."""


@dataclass(frozen=True)
class Tolerance:
    """When a pose counts as right."""

    # right within 2 m and 5 deg: the one definition of the product, which the map-free pose models' confidence
    # and the default registration confidence (verify.DEFAULT_CONFIDENCE) also calibrate to
    max_position_error: float = 2.0  # metres
    max_rotation_error: float = np.radians(5.0)
    positive_radius: float = 3.0  # metres (2-D), for retrieval
    negative_distance: float = 20.0  # metres (2-D), for the hard negatives


def threshold_for_precision(scores: np.ndarray, labels: np.ndarray, target: float) -> tuple[float, float, float]:
    """The lowest score threshold (accept score >= threshold) whose accepted set reaches `target` precision:
    (threshold, precision, recall). When none does, the threshold accepts nothing (inf, 1, 0)."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    order = np.argsort(-scores, kind="stable")
    scores, labels = scores[order], labels[order]
    last = np.r_[scores[1:] != scores[:-1], True]  # a cut only between different scores
    true_accepted = np.cumsum(labels)[last]
    accepted = np.arange(1, len(scores) + 1)[last]
    precision = true_accepted / accepted
    good = np.flatnonzero(precision >= target)
    if len(good) == 0 or labels.sum() == 0:
        return float("inf"), 1.0, 0.0
    best = good[-1]
    return float(scores[last][best]), float(precision[best]), float(true_accepted[best] / labels.sum())


def calibration_samples(located: list[Located], truth: np.ndarray, tolerance: Tolerance = Tolerance(),
                        config: RegistrationConfig = RegistrationConfig()) -> dict:
    """Features and labels of every registered candidate, and the top-1 distances and labels of every query."""
    features, correct, top1_distance, top1_right = [], [], [], []
    for answer, query_pose in zip(located, truth, strict=True):
        top = answer.retrieved[0] if answer.retrieved else None
        if top is not None and top.place.pose is not None:
            top1_distance.append(top.distance)
            offset = top.place.pose[:2, 3] - query_pose[:2, 3]
            top1_right.append(np.linalg.norm(offset) <= tolerance.positive_radius)
        for candidate in answer.verification.candidates:
            if candidate.world_T_query is None:
                continue
            position, rotation = pose_errors(candidate.world_T_query[None], query_pose[None])
            registration = candidate.registration
            features.append([registration.fitness, registration.inlier_rmse / config.fitness_distance,
                             candidate.match.distance])
            correct.append(position[0] <= tolerance.max_position_error
                           and rotation[0] <= tolerance.max_rotation_error)
    return {"features": np.asarray(features, np.float64).reshape(-1, 3), "correct": np.asarray(correct, bool),
            "top1_distance": np.asarray(top1_distance, np.float64), "top1_right": np.asarray(top1_right, bool)}


def fit_calibration(samples: dict, target_precision: float = 0.99) -> Calibration:
    if not 0 < target_precision <= 1:
        raise CalibrationError(f"target precision must be in (0, 1], got {target_precision}")
    correct = samples["correct"]
    if correct.all() or not correct.any():
        raise CalibrationError(
            f"{int(correct.sum())} of {len(correct)} registered candidates are right under the ground truth; "
            "calibration needs both right and wrong ones (query a session that also leaves the mapped area, or "
            "verify more candidates per query)"
        )
    model = LogisticRegression(C=10.0).fit(samples["features"], correct)
    confidence = model.predict_proba(samples["features"])[:, 1]
    threshold, precision, recall = threshold_for_precision(confidence, correct, target_precision)
    distance_threshold, distance_precision, distance_recall = threshold_for_precision(
        -samples["top1_distance"], samples["top1_right"], target_precision)
    report = {"candidates": len(correct), "right_candidates": int(correct.sum()), "verification_precision": precision,
              "verification_recall": recall, "queries": len(samples["top1_right"]),
              "top1_right": int(samples["top1_right"].sum()), "descriptor_precision": distance_precision,
              "descriptor_recall": distance_recall}
    return Calibration(calibrated=True, coefficients=tuple(float(c) for c in model.coef_[0]),
                       intercept=float(model.intercept_[0]), confidence_threshold=threshold,
                       descriptor_threshold=None if np.isinf(distance_threshold) else -distance_threshold,
                       target_precision=target_precision, report=report)


def with_hard_negatives(located: list[Located], sequence: Sequence, frames: list[int], scans: PlaceScans,
                        tolerance: Tolerance = Tolerance(), config: RegistrationConfig = RegistrationConfig()
                        ) -> list[Located]:
    """Each answer with its hardest negative (see the module notes) registered too, where it has one."""
    extended = []
    for answer, frame in zip(located, frames, strict=True):
        position = sequence.poses[frame][:2, 3]
        verified = {c.match.id for c in answer.verification.candidates}
        far = [m for m in answer.matches if m.id not in verified and m.place.pose is not None
               and np.linalg.norm(m.place.pose[:2, 3] - position) >= tolerance.negative_distance]
        if far:
            negative = verify(sequence.read(frame).points, far[:1], scans, Calibration(), config)
            candidates = answer.verification.candidates + negative.candidates
            answer = replace(answer, verification=Verification(candidates, calibrated=False))
        extended.append(answer)
    return extended


def calibrate_database(database_path: str | Path, sequence_path: str | Path, target_precision: float = 0.99,
                       every: int = 1, k: int = 20, verify_top: int = 3, tolerance: Tolerance = Tolerance(),
                       config: RegistrationConfig = RegistrationConfig(), progress=None,
                       encoder_options: dict | None = None) -> Calibration:
    """Locate every `every`-th frame of the sequence against the database, fit, store and return the calibration
    (`encoder_options`: how the database's encoder is built again, see `database_encoder`)."""
    sequence = open_sequence(sequence_path)
    if sequence.poses is None:
        raise CalibrationError(f"{sequence_path}: has no poses; calibration needs ground truth")
    frames = list(range(0, len(sequence), every))
    with PlaceDatabase.open(database_path) as database:
        localiser = Localiser(database, database_encoder(database, encoder_options), calibration=Calibration(),
                              config=LocaliseConfig(register_all=True), registration=config)
        located = localiser.locate_sequence(sequence, frames, progress, top_n=k, verify_top=verify_top)
    located = with_hard_negatives(located, sequence, frames, PlaceScans(database_path), tolerance, config)
    calibration = fit_calibration(calibration_samples(located, sequence.poses[frames], tolerance, config),
                                  target_precision)
    calibration.save(database_path)
    return calibration
