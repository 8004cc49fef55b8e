"""Loop closures for SLAM: retrieval within one sequence, verified by registration, written for g2o and as CSV.

A frame is a query once `exclusion` seconds have passed; its candidates are the frames at least `exclusion`
seconds older (as the LoGG3D-Net protocol). The top `verify_top` candidates by the encoder's distance are
registered; the best one whose calibrated confidence reaches the threshold becomes a closure.

g2o: `EDGE_SE3:QUAT from to x y z qx qy qz qw` + the 21 upper-triangular entries of the 6x6 information
matrix, from = the older frame, to = the query, the measurement = from_T_to. Vertex ids are frame indices.
Only the closures are written; merge them with the odometry edges of the SLAM graph. The information matrix is
open3d's (Gauss-Newton of the point-to-point residuals at the fitness distance), reordered to g2o's
(translation, quaternion vector) and scaled for the quaternion's half angle.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lidarplace.evaluation.retrieval import cosine_top_k
from lidarplace.files import write_atomic
from lidarplace.localisation.place_scans import DEFAULT_VOXEL, downsample
from lidarplace.localisation.verify import Calibration, QueryRegistration, Registration, RegistrationConfig
from lidarplace.models.encoder import Encoder
from lidarplace.scans.sequence import Sequence

CSV_FIELDS = ("from_frame", "to_frame", "from_time", "to_time", "descriptor_distance", "fitness", "inlier_rmse",
              "confidence", "x", "y", "z", "qw", "qx", "qy", "qz", "yaw_deg")


@dataclass(frozen=True)
class Closure:
    from_frame: int  # the older frame
    to_frame: int  # the query
    descriptor_distance: float
    registration: Registration  # place_T_query = from_T_to
    confidence: float


def find_loop_closures(sequence: Sequence, encoder: Encoder, calibration: Calibration, times: np.ndarray,
                       exclusion: float = 30.0, candidates: int = 10, verify_top: int = 2,
                       config: RegistrationConfig = RegistrationConfig(), voxel_size: float = DEFAULT_VOXEL,
                       progress: Callable[[int, int], None] | None = None) -> list[Closure]:
    times = np.asarray(times, np.float64)
    if times.shape != (len(sequence),) or np.any(np.diff(times) < 0):
        raise ValueError(f"expected {len(sequence)} non-decreasing frame times, got shape {times.shape}")
    if not calibration.calibrated:
        raise ValueError("loop closures need a calibrated verification threshold; run `lidarplace calibrate` "
                         "on a sequence with ground truth first")
    descriptions = encoder.describe_batch([scan.points for scan in sequence])
    vectors = np.stack([d.vector for d in descriptions])
    limits = np.searchsorted(times, times - exclusion, side="right")  # frames old enough for each query
    queries = np.flatnonzero((times - times[0] >= exclusion) & (limits > 0))

    @lru_cache(maxsize=4 * (verify_top + 1))
    def cloud(frame: int) -> np.ndarray:
        return downsample(sequence.read(frame).xyz, voxel_size)

    closures = []
    for done, query in enumerate(queries, 1):
        rows, distances = cosine_top_k(vectors[query:query + 1], vectors, candidates, limits[query:query + 1])
        rows = rows[0][rows[0] >= 0]
        yaws = None
        distances = distances[0, :len(rows)]
        if encoder.reranks:
            reranked = encoder.rerank(descriptions[query].payload, np.stack([descriptions[r].payload for r in rows]))
            distances, yaws = reranked.distances, reranked.yaws
        order = np.argsort(distances, kind="stable")[:verify_top]
        best, registrar = None, QueryRegistration(cloud(int(query)), config)
        for i in order:
            registration = registrar.onto(cloud(int(rows[i])), None if yaws is None else float(yaws[i]))
            confidence = calibration.confidence(registration, float(distances[i]), config)
            if confidence >= calibration.confidence_threshold and (best is None or confidence > best.confidence):
                best = Closure(int(rows[i]), int(query), float(distances[i]), registration, confidence)
        if best is not None:
            closures.append(best)
        if progress is not None:
            progress(done, len(queries))
    return closures


def g2o_information(information: np.ndarray) -> np.ndarray:
    """open3d's 6x6 information in (rotation, translation) increments -> g2o's (translation, quaternion xyz)."""
    order = [3, 4, 5, 0, 1, 2]
    reordered = np.asarray(information, np.float64)[np.ix_(order, order)]
    scale = np.array([1.0, 1.0, 1.0, 2.0, 2.0, 2.0])  # rotation angle = 2 x quaternion vector, small angles
    return reordered * scale[:, None] * scale[None, :]


def _translation_quaternion(transform: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation and the (w, x, y, z) quaternion with w >= 0."""
    xyzw = Rotation.from_matrix(transform[:3, :3]).as_quat()
    quaternion = xyzw[[3, 0, 1, 2]]
    return transform[:3, 3], quaternion if quaternion[0] >= 0 else -quaternion


def g2o_lines(closures: list[Closure]) -> list[str]:
    lines = []
    rows, columns = np.triu_indices(6)
    for closure in closures:
        translation, (w, x, y, z) = _translation_quaternion(closure.registration.place_T_query)
        information = g2o_information(closure.registration.information)[rows, columns]
        values = [*translation, x, y, z, w, *information]
        lines.append(f"EDGE_SE3:QUAT {closure.from_frame} {closure.to_frame} " + " ".join(f"{v:.9g}" for v in values))
    return lines


def write_closures(closures: list[Closure], times: np.ndarray, g2o_path: str | Path,
                   csv_path: str | Path | None = None) -> tuple[Path, Path]:
    """The g2o lines and the CSV (default: beside the g2o file, suffix .csv), each written atomically."""
    g2o_path = Path(g2o_path)
    csv_path = Path(csv_path) if csv_path is not None else g2o_path.with_suffix(".csv")
    write_atomic(g2o_path, "".join(line + "\n" for line in g2o_lines(closures)).encode())
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(CSV_FIELDS)
    for closure in closures:
        registration = closure.registration
        translation, quaternion = _translation_quaternion(registration.place_T_query)
        writer.writerow([closure.from_frame, closure.to_frame, f"{times[closure.from_frame]:.6f}",
                         f"{times[closure.to_frame]:.6f}", f"{closure.descriptor_distance:.6f}",
                         f"{registration.fitness:.6f}", f"{registration.inlier_rmse:.6f}",
                         f"{closure.confidence:.6f}", *(f"{v:.6f}" for v in translation),
                         *(f"{v:.9f}" for v in quaternion), f"{np.degrees(registration.yaw):.4f}"])
    write_atomic(csv_path, buffer.getvalue().encode())
    return g2o_path, csv_path


def read_g2o_edges(path: str | Path) -> list[tuple[int, int, np.ndarray, np.ndarray]]:
    """(from, to, from_T_to 4x4, information 6x6) of each EDGE_SE3:QUAT line of a g2o file."""
    edges = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        fields = line.split()
        if not fields or fields[0] != "EDGE_SE3:QUAT":
            continue
        if len(fields) != 3 + 7 + 21:
            raise ValueError(f"{path}:{number}: EDGE_SE3:QUAT with {len(fields)} fields; expected 31")
        values = np.array(fields[3:], dtype=np.float64)
        transform = np.eye(4)
        transform[:3, 3] = values[:3]
        transform[:3, :3] = Rotation.from_quat(values[3:7]).as_matrix()
        information = np.zeros((6, 6))
        information[np.triu_indices(6)] = values[7:]
        information = information + np.triu(information, 1).T
        edges.append((int(fields[1]), int(fields[2]), transform, information))
    return edges
