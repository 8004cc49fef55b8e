"""Scoring descriptors against ground truth from poses, by the rules of a `Protocol`.

All metrics are fractions in [0, 1]. For every query with a positive, recall@N counts a hit when one of the
first N retrieved database frames is a positive; recall@1% uses N = max(round(len(db) / 100), 1) (Python
rounding, half to even); MRR is the mean of 1 / rank over the queries hit within the first `num_recall`
(Wild-Places: hits only). The precision-recall sweep looks at the top-1 match of every query, with or without a
positive: it is a predicted match when its distance is below the threshold (strictly), then a TP when it lies
within the positive radius, an FP when it lies beyond the ignore radius (beyond the positive radius when
there is none) and neither in between; an unpredicted query is an FN when it has a positive, else a TN.
F1 counts only where TP > 0 (LoGG3D-Net); the best point is the first threshold of highest F1.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lidarplace.evaluation.groundtruth import (
    GroundTruth,
    across_sessions_truth,
    metric_distance,
    positions_of,
    within_radius,
    within_sequence_truth,
)
from lidarplace.evaluation.protocols import Protocol
from lidarplace.evaluation.retrieval import Search, cosine_top_k, run_search

_NORM_TOLERANCE = 1e-3


class EvaluationError(ValueError):
    """Descriptors, poses or sessions that cannot be scored as given."""


@dataclass(frozen=True)
class Session:
    """One recorded session: a descriptor per frame (in frame order) and a pose per frame."""

    name: str
    descriptors: np.ndarray  # float32 (F, D), L2-normalised
    poses: np.ndarray  # (F, 4, 4) world_T_sensor, or (F, 2 | 3) positions


def check_descriptors(descriptors: np.ndarray, frames: int, what: str = "descriptors") -> np.ndarray:
    array = np.asarray(descriptors)
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
        raise EvaluationError(f"{what}: expected a numeric (frames, dim) array, got shape {array.shape} "
                              f"dtype {array.dtype}")
    if len(array) != frames:
        raise EvaluationError(f"{what}: {len(array)} descriptors for {frames} frames; expected one per frame")
    array = array.astype(np.float32, copy=False)
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        raise EvaluationError(f"{what}: {int(bad.sum())} descriptors hold NaN or infinite values "
                              f"(first at frame {int(np.argmax(bad))})")
    norms = np.linalg.norm(array.astype(np.float64), axis=1)
    off = np.abs(norms - 1.0) > _NORM_TOLERANCE
    if off.any():
        first = int(np.argmax(off))
        raise EvaluationError(f"{what}: {int(off.sum())} descriptors are not L2-normalised (frame {first} has "
                              f"norm {norms[first]:.4g}); expected unit rows, cosine similarity = inner product")
    return array


def one_percent_k(database_size: int) -> int:
    return max(round(database_size / 100), 1)


def score(query_descriptors: np.ndarray, db_descriptors: np.ndarray, query_positions: np.ndarray,
          db_positions: np.ndarray, truth: GroundTruth, protocol: Protocol,
          search: Search | None = None) -> dict:
    """Metrics, the precision-recall sweep and per-query outcomes of already checked inputs."""
    if query_descriptors.shape[1] != db_descriptors.shape[1]:
        raise EvaluationError(f"query descriptors have {query_descriptors.shape[1]} dimensions, database "
                              f"descriptors {db_descriptors.shape[1]}; expected the same encoder for both")
    query_rows = np.flatnonzero(truth.is_query)
    limits = truth.database_size[query_rows]
    across = protocol.kind == "across-sessions"
    k = min(max(protocol.num_recall, one_percent_k(len(db_positions)) if across else 1), len(db_positions))
    if search is None:
        ids, distances = cosine_top_k(query_descriptors[query_rows], db_descriptors, k, None if across else limits)
    else:
        ids, distances = run_search(search, query_rows, limits, k)

    retrieved = ids >= 0
    true_distance = np.where(retrieved, metric_distance(query_positions[query_rows][:, None],
                                                        db_positions[np.maximum(ids, 0)]), np.inf)
    hits = within_radius(true_distance, protocol) & retrieved
    has_positive = truth.has_positive[query_rows]
    first_hit = np.where(hits.any(axis=1), np.argmax(hits, axis=1), np.iinfo(np.int64).max)

    result = {
        "protocol": protocol.name,
        "kind": protocol.kind,
        "num_database": len(db_positions),
        "num_queries": len(query_rows),
        "num_with_positive": int(has_positive.sum()),
        "warnings": truth.warnings,
        **_recall_metrics(first_hit[has_positive], len(db_positions), protocol),
        **_precision_recall(distances[:, 0], true_distance[:, 0], has_positive, protocol),
    }
    result["queries"] = {
        "query_id": query_rows,
        "top1_id": ids[:, 0],
        "distance": distances[:, 0],
        "true_distance": true_distance[:, 0],
        "has_positive": has_positive,
        "outcome": _outcomes(distances[:, 0], true_distance[:, 0], has_positive, result["f1_threshold"], protocol),
        "x": query_positions[query_rows, 0],
        "y": query_positions[query_rows, 1],
    }
    return result


def _recall_metrics(first_hit: np.ndarray, database_size: int, protocol: Protocol) -> dict:
    if len(first_hit) == 0:
        return {"recall_at_n": None, "recall_at_1": None, "recall_at_1_percent": None,
                "one_percent_k": None, "mrr": None}
    ranks = np.arange(1, protocol.num_recall + 1)
    recall_at_n = (first_hit[:, None] < ranks[None, :]).mean(axis=0)
    in_list = first_hit < protocol.num_recall
    metrics = {
        "recall_at_n": recall_at_n.tolist(),
        "recall_at_1": float(recall_at_n[0]),
        "recall_at_1_percent": None,
        "one_percent_k": None,
        "mrr": float(np.mean(1.0 / (first_hit[in_list] + 1))) if in_list.any() else 0.0,
    }
    if protocol.kind == "across-sessions":
        cut = one_percent_k(database_size)
        metrics["one_percent_k"] = cut
        metrics["recall_at_1_percent"] = float(np.mean(first_hit < cut))
    return metrics


def _match_classes(true_distance: np.ndarray, protocol: Protocol) -> tuple[np.ndarray, np.ndarray]:
    correct = within_radius(true_distance, protocol)
    wrong = ~correct if protocol.ignore_radius is None else true_distance > protocol.ignore_radius
    return correct, wrong


def _count_below(values: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    return np.searchsorted(np.sort(values), thresholds, side="left")


def _precision_recall(top1_distance, top1_true_distance, has_positive, protocol: Protocol) -> dict:
    thresholds = np.linspace(protocol.threshold_min, protocol.threshold_max, protocol.num_thresholds)
    correct, wrong = _match_classes(top1_true_distance, protocol)
    tp = _count_below(top1_distance[correct], thresholds)
    fp = _count_below(top1_distance[wrong], thresholds)
    fn = has_positive.sum() - _count_below(top1_distance[has_positive], thresholds)
    tn = (~has_positive).sum() - _count_below(top1_distance[~has_positive], thresholds)
    scored = tp > 0
    precision = np.divide(tp, tp + fp, out=np.zeros(len(thresholds)), where=scored)
    recall = np.divide(tp, tp + fn, out=np.zeros(len(thresholds)), where=scored)
    f1 = np.divide(2 * precision * recall, precision + recall, out=np.zeros(len(thresholds)), where=scored)
    best = int(np.argmax(f1))
    found = bool(f1[best] > 0)
    return {
        "max_f1": float(f1[best]),
        "f1_precision": float(precision[best]) if found else 0.0,
        "f1_recall": float(recall[best]) if found else 0.0,
        "f1_threshold": float(thresholds[best]) if found else None,
        "f1_counts": {name: int(counts[best]) if found else None
                      for name, counts in (("tp", tp), ("fp", fp), ("tn", tn), ("fn", fn))},
        "pr_curve": {"thresholds": thresholds, "precision": precision, "recall": recall, "f1": f1},
    }


def _outcomes(top1_distance, top1_true_distance, has_positive, threshold, protocol: Protocol) -> np.ndarray:
    """TP / FP / TN / FN / ignored of each query at the best threshold (no threshold: nothing predicted)."""
    predicted = top1_distance < threshold if threshold is not None else np.zeros(len(top1_distance), bool)
    correct, wrong = _match_classes(top1_true_distance, protocol)
    return np.select(
        [predicted & correct, predicted & wrong, predicted, has_positive],
        ["TP", "FP", "ignored", "FN"],
        default="TN",
    )


def evaluate_within_sequence(descriptors: np.ndarray, poses: np.ndarray, times: np.ndarray,
                             protocol: Protocol, search: Search | None = None) -> dict:
    """Loop closure inside one sequence (kitti-logg3d, mulran-logg3d, wildplaces-intra)."""
    positions = positions_of(poses, protocol.position_dims)
    descriptors = check_descriptors(descriptors, len(positions))
    truth = within_sequence_truth(positions, times, protocol)
    if not truth.is_query.any():
        start = f" and at least {protocol.queries_from:g} s after the start" if protocol.queries_from else ""
        raise EvaluationError(f"no frame comes {protocol.time_exclusion:g} s after the first one{start}: "
                              f"the sequence has no queries under {protocol.name}")
    return score(descriptors, descriptors, positions, positions, truth, protocol, search)


def evaluate_across_sessions(db_descriptors: np.ndarray, db_poses: np.ndarray, query_descriptors: np.ndarray,
                             query_poses: np.ndarray, protocol: Protocol, search: Search | None = None) -> dict:
    """Every query frame of one session against the whole database of another (pnv, wildplaces-inter)."""
    db_positions = positions_of(db_poses, protocol.position_dims, "database poses")
    query_positions = positions_of(query_poses, protocol.position_dims, "query poses")
    if len(db_positions) == 0 or len(query_positions) == 0:
        raise EvaluationError(f"{len(db_positions)} database and {len(query_positions)} query frames; "
                              "expected at least one of each")
    db_descriptors = check_descriptors(db_descriptors, len(db_positions), "database descriptors")
    query_descriptors = check_descriptors(query_descriptors, len(query_positions), "query descriptors")
    truth = across_sessions_truth(query_positions, db_positions, protocol)
    return score(query_descriptors, db_descriptors, query_positions, db_positions, truth, protocol, search)


def evaluate_session_pairs(sessions: Sequence[Session], protocol: Protocol,
                           pairs: Sequence[tuple[int, int]] | None = None,
                           search_for: Callable[[Session, Session], Search] | None = None) -> dict:
    """Score ordered (database, query) pairs of sessions, every ordered pair by default, and average recall@N,
    recall@1% and MRR over the pairs, unweighted. Pairs where no query has a positive are left out of the
    averages and listed as skipped."""
    if len(sessions) < 2:
        raise EvaluationError(f"need at least two sessions to evaluate across sessions, got {len(sessions)}")
    names = [session.name for session in sessions]
    if len(set(names)) != len(names):
        raise EvaluationError(f"session names must differ, got {names}")
    pairs = list(itertools.permutations(range(len(sessions)), 2) if pairs is None else pairs)
    for db_index, query_index in pairs:
        if db_index == query_index or not (0 <= db_index < len(sessions) and 0 <= query_index < len(sessions)):
            raise EvaluationError(f"bad session pair ({db_index}, {query_index}); expected two different "
                                  f"indices below {len(sessions)}")
    results = []
    for db_index, query_index in pairs:
        database, query = sessions[db_index], sessions[query_index]
        search = search_for(database, query) if search_for is not None else None
        result = evaluate_across_sessions(database.descriptors, database.poses, query.descriptors, query.poses,
                                          protocol, search)
        results.append({"database": database.name, "query": query.name, **result})
    scored = [r for r in results if r["num_with_positive"] > 0]
    summary = {
        "protocol": protocol.name,
        "kind": protocol.kind,
        "sessions": names,
        "pairs": results,
        "skipped_pairs": [[r["database"], r["query"]] for r in results if r["num_with_positive"] == 0],
    }
    if not scored:
        return summary | {"recall_at_n": None, "recall_at_1": None, "recall_at_1_percent": None, "mrr": None}
    recall_at_n = np.mean([r["recall_at_n"] for r in scored], axis=0)
    return summary | {
        "recall_at_n": recall_at_n.tolist(),
        "recall_at_1": float(recall_at_n[0]),
        "recall_at_1_percent": float(np.mean([r["recall_at_1_percent"] for r in scored])),
        "mrr": float(np.mean([r["mrr"] for r in scored])),
    }
