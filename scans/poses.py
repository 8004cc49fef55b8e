"""Pose files and pose arithmetic. A pose is a 4x4 float64 world_T_sensor matrix."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from lidarplace.files import write_atomic
from lidarplace.scans.errors import InputError


class PoseFileError(InputError):
    pass


def from_rows(rows: np.ndarray) -> np.ndarray:
    """(F, 12) row-major 3x4 matrices -> (F, 4, 4) poses."""
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
    return poses


def to_rows(poses: np.ndarray) -> np.ndarray:
    return np.asarray(poses, dtype=np.float64)[:, :3, :4].reshape(-1, 12)


def check_poses(poses: np.ndarray, source: str = "<poses>") -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise PoseFileError(source, f"expected (F, 4, 4) poses, got shape {poses.shape}")
    if not np.isfinite(poses).all():
        raise PoseFileError(source, "poses hold NaN or infinite values")
    rotation = poses[:, :3, :3]
    error = np.abs(rotation @ rotation.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if (error > 1e-3).any():
        bad = int(np.argmax(error > 1e-3))
        raise PoseFileError(source, f"pose {bad} has a rotation that is not orthonormal (error {error[bad]:.2g})")
    return poses


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """KITTI layout: 12 values a line (3x4 row-major), separated by spaces or commas."""
    path = Path(path)
    text = path.read_text().replace(",", " ")
    lines = [line for line in text.splitlines() if line.strip()]
    try:
        rows = np.array([[float(v) for v in line.split()] for line in lines], dtype=np.float64)
    except ValueError as error:
        raise PoseFileError(path, f"not numeric: {error}") from None
    if rows.ndim != 2 or rows.shape[1] != 12:
        counts = sorted({len(line.split()) for line in lines})
        raise PoseFileError(path, f"lines hold {counts} values; expected 12 (a 3x4 row-major matrix)")
    return check_poses(from_rows(rows), str(path))


def write_kitti_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    rows = to_rows(check_poses(poses))
    write_atomic(path, "".join(" ".join(format(float(v), ".17g") for v in row) + "\n" for row in rows).encode())


def read_times(path: str | os.PathLike) -> np.ndarray:
    path = Path(path)
    try:
        times = np.array([float(line.split()[0]) for line in path.read_text().splitlines() if line.strip()])
    except ValueError as error:
        raise PoseFileError(path, f"not numeric: {error}") from None
    if not np.isfinite(times).all():
        raise PoseFileError(path, "times hold NaN or infinite values")
    if (np.diff(times) < 0).any():
        raise PoseFileError(path, f"times go backwards at line {int(np.argmax(np.diff(times) < 0)) + 2}")
    return times


def write_times(path: str | os.PathLike, times: np.ndarray) -> None:
    write_atomic(path, "".join(format(float(t), ".17g") + "\n" for t in np.asarray(times, dtype=np.float64)).encode())


def read_kitti_calib_tr(path: str | os.PathLike) -> np.ndarray:
    """`Tr` of a KITTI odometry calib.txt: the 4x4 camera_T_velodyne."""
    path = Path(path)
    for line in path.read_text().splitlines():
        key, _, values = line.partition(":")
        if key.strip() in ("Tr", "Tr_velo_to_cam"):
            numbers = [float(v) for v in values.split()]
            if len(numbers) != 12:
                raise PoseFileError(path, f"Tr holds {len(numbers)} values; expected 12")
            return from_rows(np.array([numbers]))[0]
    raise PoseFileError(path, "has no 'Tr:' line (camera_T_velodyne)")


def camera_to_lidar_poses(camera_poses: np.ndarray, camera_T_lidar: np.ndarray) -> np.ndarray:
    """KITTI's poses are of the left camera in the first camera's frame; express them for the LiDAR.

    world_T_lidar = inv(Tr) @ world_T_camera @ Tr, so that the world is the first LiDAR frame.
    """
    return np.linalg.inv(camera_T_lidar) @ camera_poses @ camera_T_lidar


_QUATERNION = ("qw", "qx", "qy", "qz")
_EULER = ("roll", "pitch", "yaw")


def read_pose_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None, list[str] | None]:
    """Poses from a CSV, in one of two forms.

    - no header, 12 values a row: 3x4 row-major matrices (as `poses_00.csv`);
    - a header naming x, y, z and either qw, qx, qy, qz or roll, pitch, yaw (radians), optionally a
      `timestamp` (or `time`) column and a `file` column naming each row's scan.

    Returns (poses, times or None, file names or None).
    """
    path = Path(path)
    with open(path, newline="") as stream:
        rows = [row for row in csv.reader(stream) if row and any(cell.strip() for cell in row)]
    if not rows:
        raise PoseFileError(path, "is empty; expected pose rows")
    try:
        [float(v) for v in rows[0]]
        has_header = False
    except ValueError:
        has_header = True
    if not has_header:
        if {len(row) for row in rows} != {12}:
            raise PoseFileError(path, "rows without a header must hold 12 values (3x4 row-major)")
        return check_poses(from_rows(np.array(rows, dtype=np.float64)), str(path)), None, None
    names = [name.strip().lower() for name in rows[0]]
    table = rows[1:]
    column = {name: i for i, name in enumerate(names)}

    def numbers(name: str) -> np.ndarray:
        try:
            return np.array([float(row[column[name]]) for row in table])
        except (ValueError, IndexError) as error:
            raise PoseFileError(path, f"column {name!r}: {error}") from None

    if not {"x", "y", "z"} <= set(column):
        raise PoseFileError(path, f"header {names} lacks x, y, z")
    if set(_QUATERNION) <= set(column):
        wxyz = np.column_stack([numbers(name) for name in _QUATERNION])
        rotation = Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_matrix()
    elif set(_EULER) <= set(column):
        rpy = np.column_stack([numbers(name) for name in _EULER])
        rotation = Rotation.from_euler("xyz", rpy).as_matrix()
    else:
        raise PoseFileError(path, f"header {names} has neither qw, qx, qy, qz nor roll, pitch, yaw")
    poses = np.tile(np.eye(4), (len(table), 1, 1))
    poses[:, :3, :3] = rotation
    poses[:, :3, 3] = np.column_stack([numbers(axis) for axis in "xyz"])
    time_name = next((name for name in ("timestamp", "time", "t") if name in column), None)
    times = numbers(time_name) if time_name else None
    files = [row[column["file"]].strip() for row in table] if "file" in column else None
    return check_poses(poses, str(path)), times, files


def travelled(poses: np.ndarray) -> np.ndarray:
    """(N,) metres of path in the plane from the first pose to each."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :2, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def pose_errors(estimates: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and rotation (rad) errors of (N, 4, 4) estimates against (N, 4, 4) ground truth."""
    estimates, truth = np.asarray(estimates, np.float64), np.asarray(truth, np.float64)
    position = np.linalg.norm(estimates[:, :3, 3] - truth[:, :3, 3], axis=1)
    relative = np.einsum("nji,njk->nik", estimates[:, :3, :3], truth[:, :3, :3])
    cosine = (np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0
    return position, np.arccos(np.clip(cosine, -1.0, 1.0))
