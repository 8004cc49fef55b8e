"""Ground truth from poses: which queries revisit a place, and the positives of each one.

Positions are the translations of the poses as given (world x, y, z; 2-D protocols use x, y). LoGG3D-Net
measures KITTI distances between the camera poses of ``poses.txt``; moving them to the LiDAR frame through the
extrinsic shifts each position by about 0.27 m with the heading, which on KITTI 00 turns one of the 774 revisit
queries of ``kitti-logg3d`` into a non-revisit (773).
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidarplace.evaluation.protocols import Protocol
from lidarplace.files import write_atomic


class GroundTruthError(ValueError):
    """Poses or times that ground truth cannot be computed from."""


@dataclass(frozen=True)
class PositiveSets:
    """Database rows of each query's positives, ascending, in compressed-row form."""

    indptr: np.ndarray  # int64 (Q + 1,)
    indices: np.ndarray  # int64 (total,)

    def __len__(self) -> int:
        return len(self.indptr) - 1

    def __getitem__(self, query: int) -> np.ndarray:
        return self.indices[self.indptr[query]:self.indptr[query + 1]]

    @property
    def counts(self) -> np.ndarray:
        return np.diff(self.indptr)


@dataclass(frozen=True)
class GroundTruth:
    """For every frame of the query session: whether it is a query, how many leading database rows it may
    retrieve (all of them across sessions; the frames at least `time_exclusion` older within a sequence),
    its positives among those rows, and the `degeneracy_warnings` of the protocol on these poses."""

    is_query: np.ndarray  # bool (Q,)
    database_size: np.ndarray  # int64 (Q,)
    positives: PositiveSets
    warnings: list[dict]

    @property
    def has_positive(self) -> np.ndarray:
        return self.positives.counts > 0


def positions_of(poses: np.ndarray, dims: int, what: str = "poses") -> np.ndarray:
    """float64 (F, dims) positions from (F, 4, 4) poses or (F, 2 | 3) positions."""
    array = np.asarray(poses, dtype=np.float64)
    if array.ndim == 3 and array.shape[1:] == (4, 4):
        array = array[:, :3, 3]
    elif not (array.ndim == 2 and array.shape[1] in (2, 3)):
        raise GroundTruthError(f"{what}: expected (F, 4, 4) poses or (F, 2) / (F, 3) positions, "
                               f"got shape {array.shape}")
    if array.shape[1] < dims:
        raise GroundTruthError(f"{what}: the protocol measures {dims}-D distances but positions are "
                               f"{array.shape[1]}-D")
    if not np.isfinite(array).all():
        raise GroundTruthError(f"{what}: positions hold NaN or infinite values")
    return array[:, :dims]


def metric_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=-1)


def within_radius(distance: np.ndarray, protocol: Protocol) -> np.ndarray:
    if protocol.strict_radius:
        return distance < protocol.positive_radius
    return distance <= protocol.positive_radius


def check_times(times: np.ndarray, frames: int) -> np.ndarray:
    times = np.asarray(times, dtype=np.float64)
    if times.shape != (frames,):
        raise GroundTruthError(f"expected one time per frame ({frames},), got shape {times.shape}")
    if not np.isfinite(times).all():
        raise GroundTruthError("times hold NaN or infinite values")
    if (np.diff(times) < 0).any():
        raise GroundTruthError(f"times go backwards at frame {int(np.argmax(np.diff(times) < 0)) + 1}; "
                               "expected frames in time order")
    return times


def _positive_sets(query_positions, db_positions, database_size, protocol) -> PositiveSets:
    # The KD-tree finds candidates with a little slack; the radius test itself is the one scoring uses.
    tree = cKDTree(db_positions)
    found = tree.query_ball_point(query_positions, protocol.positive_radius * (1 + 1e-9) + 1e-9)
    counts = np.fromiter((len(rows) for rows in found), dtype=np.int64, count=len(found))
    rows = np.concatenate([np.asarray(r, dtype=np.int64) for r in found]) if counts.sum() else np.zeros(0, np.int64)
    owner = np.repeat(np.arange(len(found)), counts)
    keep = (rows < database_size[owner]) & within_radius(
        metric_distance(query_positions[owner], db_positions[rows]), protocol)
    rows, owner = rows[keep], owner[keep]
    order = np.lexsort((rows, owner))
    indptr = np.concatenate([[0], np.cumsum(np.bincount(owner, minlength=len(found)))]).astype(np.int64)
    return PositiveSets(indptr, rows[order])


WARN_SHARE = 0.5


def _all_within(query_positions, db_positions, database_size, radius: float) -> np.ndarray:
    """Whether every database row a query may retrieve lies at most `radius` from it."""
    # Only a query with at least as many rows in the ball as it may retrieve can qualify; check those exactly.
    in_ball = cKDTree(db_positions).query_ball_point(query_positions, radius * (1 + 1e-9) + 1e-9,
                                                     return_length=True)
    covered = np.zeros(len(query_positions), bool)
    for query in np.flatnonzero((in_ball >= database_size) & (database_size > 0)):
        covered[query] = metric_distance(query_positions[query], db_positions[:database_size[query]]).max() <= radius
    return covered


def degeneracy_warnings(query_positions, db_positions, is_query, database_size, positives: PositiveSets,
                        protocol: Protocol) -> list[dict]:
    """Warnings for a protocol that cannot count an error on at least `WARN_SHARE` of the queries:
    `no-negative` where every database row a query may retrieve is a positive (a wrong match is impossible),
    `no-false-positive` where every one is a positive or inside the ignore band (an FP is impossible)."""
    queries = int(is_query.sum())
    no_negative = is_query & (positives.counts == database_size)
    checks = [("no-negative", "positive_radius", no_negative,
               f"the {protocol.positive_radius:g} m positive radius", "be wrong", "recall and max-F1",
               "use a smaller positive_radius (--set positive_radius=...)")]
    if protocol.ignore_radius is not None:
        no_false_positive = is_query & _all_within(query_positions, db_positions, database_size,
                                                   protocol.ignore_radius)
        # Where the band adds no query to those without a negative, the positive radius alone is to blame.
        if no_false_positive.sum() > no_negative.sum():
            checks.append(("no-false-positive", "ignore_radius", no_false_positive,
                           f"the {protocol.ignore_radius:g} m ignore band (or is a positive)",
                           "count as a false positive", "precision and max-F1",
                           "use --set ignore_radius=none or a smaller ignore_radius"))
    warnings = []
    for kind, field_name, affected, where, cannot, metrics, fix in checks:
        count = int(affected.sum())
        if queries == 0 or count / queries < WARN_SHARE:
            continue
        if count == queries:
            what = f"all {queries} queries lies within {where}: no match can {cannot}, so {metrics} mean nothing"
        else:
            what = (f"{count} of {queries} queries ({count / queries:.1%}) lies within {where}: their matches "
                    f"cannot {cannot}, so only the other {queries - count} can add errors to {metrics}")
        warnings.append({
            "kind": kind, "field": field_name, "value": getattr(protocol, field_name),
            "num_affected": count, "num_queries": queries, "share": count / queries, "degenerate": count == queries,
            "message": f"{protocol.name}: every database frame of {what}; {fix}",
        })
    return warnings


def within_sequence_truth(poses: np.ndarray, times: np.ndarray, protocol: Protocol) -> GroundTruth:
    """Loop-closure ground truth: frame q is a query when a frame at least `time_exclusion` older exists and it
    comes at least `queries_from` after the first frame, and a revisit when one of those older frames lies
    within `positive_radius`."""
    if protocol.kind != "within-sequence":
        raise GroundTruthError(f"protocol {protocol.name!r} is {protocol.kind}; expected a within-sequence one")
    positions = positions_of(poses, protocol.position_dims)
    times = check_times(times, len(positions))
    database_size = np.searchsorted(times, times - protocol.time_exclusion, side="right").astype(np.int64)
    positives = _positive_sets(positions, positions, database_size, protocol)
    is_query = (database_size > 0) & (times - times[0] >= protocol.queries_from)
    return GroundTruth(is_query, database_size, positives,
                       degeneracy_warnings(positions, positions, is_query, database_size, positives, protocol))


def across_sessions_truth(query_poses: np.ndarray, db_poses: np.ndarray, protocol: Protocol) -> GroundTruth:
    """Place-recognition ground truth between two sessions: every query frame against the whole database."""
    if protocol.kind != "across-sessions":
        raise GroundTruthError(f"protocol {protocol.name!r} is {protocol.kind}; expected an across-sessions one")
    query_positions = positions_of(query_poses, protocol.position_dims, "query poses")
    db_positions = positions_of(db_poses, protocol.position_dims, "database poses")
    database_size = np.full(len(query_positions), len(db_positions), dtype=np.int64)
    positives = _positive_sets(query_positions, db_positions, database_size, protocol)
    is_query = np.ones(len(query_positions), bool)
    return GroundTruth(is_query, database_size, positives,
                       degeneracy_warnings(query_positions, db_positions, is_query, database_size, positives,
                                           protocol))


def groundtruth_filename(protocol: Protocol) -> str:
    """Named by its parameters, as LoGG3D-Net names its tuples: is_revisit_D-3_T-30.npz, positives_D-25_2D.npz."""
    if protocol.kind == "within-sequence":
        stem = f"is_revisit_D-{protocol.positive_radius:g}_T-{protocol.time_exclusion:g}"
        if protocol.queries_from:
            stem += f"_from-{protocol.queries_from:g}"
    else:
        stem = f"positives_D-{protocol.positive_radius:g}"
    if protocol.position_dims == 2:
        stem += "_2D"
    if protocol.strict_radius:
        stem += "_strict"
    return stem + ".npz"


def save_groundtruth(folder: str | os.PathLike, truth: GroundTruth, protocol: Protocol) -> Path:
    path = Path(folder) / groundtruth_filename(protocol)
    buffer = io.BytesIO()
    np.savez(buffer, is_query=truth.is_query, database_size=truth.database_size,
             has_positive=truth.has_positive, positives_indptr=truth.positives.indptr,
             positives_indices=truth.positives.indices, protocol=np.array(protocol.model_dump_json()),
             warnings=np.array(json.dumps(truth.warnings)))
    write_atomic(path, buffer.getvalue())
    return path


def load_groundtruth(path: str | os.PathLike) -> tuple[GroundTruth, dict]:
    """The ground truth of a file written by `save_groundtruth`, and the protocol values it was made with."""
    try:
        with np.load(path, allow_pickle=False) as data:
            truth = GroundTruth(data["is_query"], data["database_size"],
                                PositiveSets(data["positives_indptr"], data["positives_indices"]),
                                json.loads(str(data["warnings"])))
            protocol = json.loads(str(data["protocol"]))
    except (OSError, KeyError, ValueError) as error:
        raise GroundTruthError(f"{path}: not a ground-truth file written by lidarplace ({error})") from None
    return truth, protocol
