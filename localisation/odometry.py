"""LiDAR odometry: a drive's poses from its own scans, each registered onto the one before it
(`lidarplace.localisation.verify.register`: small_gicp from a ScanContext yaw). What gives a window of earlier scans
their poses in the newest one's frame where the drive has no odometry of its own."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from lidarplace.localisation.verify import RegistrationConfig, register
from lidarplace.scans.sequence import Sequence


def lidar_odometry(sequence: Sequence, config: RegistrationConfig = RegistrationConfig(),
                   progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(N, 4, 4) poses of every frame in the first frame's sensor frame, chained from consecutive registrations."""
    poses, previous = [np.eye(4)], sequence.read(0).points
    for frame in range(1, len(sequence)):
        points = sequence.read(frame).points
        poses.append(poses[-1] @ register(points, previous, None, config).place_T_query)
        previous = points
        if progress is not None:
            progress(frame, len(sequence) - 1)
    return np.stack(poses)
