"""Stacking consecutive scans into one submap, for sensors whose single frames see too little (Livox Avia)."""

from __future__ import annotations

from collections.abc import Sequence as ListOfScans

import numpy as np

from lidarplace.scans.errors import InputError
from lidarplace.scans.preprocess import as_cloud, transform_points, voxel_downsample
from lidarplace.scans.sequence import Sequence


def _check_poses(poses: np.ndarray, count: int) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (count, 4, 4):
        raise InputError("poses", f"expected shape ({count}, 4, 4), one world_T_sensor per scan, got {poses.shape}")
    if not np.isfinite(poses).all():
        raise InputError("poses", "hold NaN or infinite values")
    if not np.allclose(poses[:, 3], [0.0, 0.0, 0.0, 1.0]):
        raise InputError("poses", "expected homogeneous 4x4 matrices with last row 0 0 0 1")
    return poses


def stack_submap(
    scans: ListOfScans[np.ndarray],
    poses: np.ndarray,
    reference: int = -1,
    voxel_size: float | None = None,
) -> np.ndarray:
    """Concatenate scans in the sensor frame of ``scans[reference]`` (the last one by default).

    ``poses`` are the scans' world_T_sensor matrices, (K, 4, 4). All scans must have the same columns (all
    xyz, or all xyz + intensity). With ``voxel_size`` the stack is voxelised (means per voxel).
    """
    if len(scans) == 0:
        raise InputError("scans", "no scans to stack; expected at least one")
    clouds = [as_cloud(scan, name=f"scans[{i}]") for i, scan in enumerate(scans)]
    if len({cloud.shape[1] for cloud in clouds}) > 1:
        raise InputError("scans", "mix (N, 3) and (N, 4) clouds; expected the same columns in every scan")
    poses = _check_poses(poses, len(clouds))
    if not -len(clouds) <= reference < len(clouds):
        raise IndexError(f"reference scan {reference} out of range for {len(clouds)} scans")
    reference_T_world = np.linalg.inv(poses[reference])
    stacked = np.concatenate(
        [transform_points(cloud, reference_T_world @ pose, check_input=False)
         for cloud, pose in zip(clouds, poses, strict=True)]
    )
    return stacked if voxel_size is None else voxel_downsample(stacked, voxel_size, check_input=False)


def sequence_submap(
    sequence: Sequence, index: int, count: int, voxel_size: float | None = None
) -> np.ndarray:
    """Submap of frames ``index - count + 1 .. index`` of a posed sequence, in the frame of frame ``index``.

    Near the start of the sequence fewer frames are stacked.
    """
    if sequence.poses is None:
        raise InputError(sequence.path, "has no poses; a submap needs one pose per scan")
    if count <= 0:
        raise ValueError(f"count must be a positive number of frames; got {count}")
    if not -len(sequence) <= index < len(sequence):
        raise IndexError(f"{sequence.path}: frame {index} out of range (0..{len(sequence) - 1})")
    index %= len(sequence)
    frames = range(max(0, index - count + 1), index + 1)
    scans = [sequence.read(i).points for i in frames]
    return stack_submap(scans, sequence.poses[list(frames)], voxel_size=voxel_size)
