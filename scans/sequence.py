"""Sequences: ordered scans with optional poses (world_T_sensor) and times.

Layouts that `open_sequence` recognises:

- ``kitti``: ``velodyne/NNNNNN.bin`` (or ``.pcd``), optional ``poses.txt`` (or the official
  ``../../poses/<name>.txt``), ``times.txt``, ``calib.txt`` and ``image_2/``. When ``calib.txt`` holds ``Tr``,
  the poses are KITTI's camera poses and are turned into LiDAR poses through it; without it they are taken
  as LiDAR poses already (what `write_sequence` writes).
- ``hku``: ``Scans/*.pcd`` with ``optimized_poses.txt`` (or ``odom_poses.txt``) and ``times.txt``, as written
  by FAST-LIO based SLAM pipelines.
- ``csv``: a folder of scan files plus ``poses.csv`` (see `lidarplace.scans.poses.read_pose_csv`).
- ROS 1 ``.bag`` and ROS 2 bag folders: see `lidarplace.scans.rosbag`.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarplace.scans.errors import InputError
from lidarplace.scans.io import SCAN_SUFFIXES, Scan, read_scan, write_kitti_bin, write_pcd
from lidarplace.scans.poses import (
    camera_to_lidar_poses,
    check_poses,
    read_kitti_calib_tr,
    read_kitti_poses,
    read_pose_csv,
    read_times,
    write_kitti_poses,
    write_times,
)


class SequenceError(InputError):
    pass


@dataclass
class Sequence:
    path: Path
    layout: str
    frames: list[str]  # one name per frame: a file path, or a message id for bags
    poses: np.ndarray | None  # (F, 4, 4) world_T_sensor
    times: np.ndarray | None  # (F,) seconds
    images: list[Path] | None
    read_frame: Callable[[int], Scan]

    def __post_init__(self):
        count = len(self.frames)
        if count == 0:
            raise SequenceError(self.path, "holds no scans")
        if self.poses is not None and len(self.poses) != count:
            raise SequenceError(self.path, f"{len(self.poses)} poses for {count} scans; expected one each")
        if self.times is not None and len(self.times) != count:
            raise SequenceError(self.path, f"{len(self.times)} times for {count} scans; expected one each")

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.frames)

    def read(self, index: int) -> Scan:
        if not -len(self) <= index < len(self):
            raise IndexError(f"{self.path}: frame {index} out of range (0..{len(self) - 1})")
        return self.read_frame(index % len(self))

    def __iter__(self) -> Iterator[Scan]:
        return (self.read(i) for i in range(len(self)))

    def positions(self) -> np.ndarray:
        if self.poses is None:
            raise SequenceError(self.path, "has no poses")
        return self.poses[:, :3, 3]


def _scan_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in SCAN_SUFFIXES and p.is_file())


def _file_sequence(path: Path, layout: str, files: list[Path], poses, times, images=None) -> Sequence:
    return Sequence(path, layout, [str(f) for f in files], poses, times, images, lambda i: read_scan(files[i]))


def _open_kitti(path: Path) -> Sequence:
    folder = path / "velodyne"
    files = _scan_files(folder)
    if not files:
        raise SequenceError(folder, "holds no .bin or .pcd scans")
    poses_file = next((p for p in (path / "poses.txt", path.parent.parent / "poses" / f"{path.name}.txt")
                       if p.is_file()), None)
    poses = read_kitti_poses(poses_file) if poses_file else None
    if poses is not None and (path / "calib.txt").is_file():
        poses = camera_to_lidar_poses(poses, read_kitti_calib_tr(path / "calib.txt"))
    times = read_times(path / "times.txt") if (path / "times.txt").is_file() else None
    image_folder = path / "image_2"
    images = sorted(image_folder.glob("*.png")) if image_folder.is_dir() else None
    if images is not None and len(images) != len(files):
        raise SequenceError(image_folder, f"{len(images)} images for {len(files)} scans; expected one each")
    return _file_sequence(path, "kitti", files, poses, times, images)


def _open_hku(path: Path) -> Sequence:
    files = sorted((path / "Scans").glob("*.pcd"))
    if not files:
        raise SequenceError(path / "Scans", "holds no .pcd scans")
    poses_file = next((p for p in (path / "optimized_poses.txt", path / "odom_poses.txt") if p.is_file()), None)
    poses = read_kitti_poses(poses_file) if poses_file else None
    times = read_times(path / "times.txt") if (path / "times.txt").is_file() else None
    return _file_sequence(path, "hku", files, poses, times)


def _open_csv(path: Path) -> Sequence:
    poses, times, names = read_pose_csv(path / "poses.csv")
    if names is not None:
        files = [path / name for name in names]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise SequenceError(path, f"poses.csv names {len(missing)} missing scans, first {missing[0]}")
    else:
        files = _scan_files(path)
    return _file_sequence(path, "csv", files, poses, times)


def open_sequence(path: str | os.PathLike, topic: str | None = None) -> Sequence:
    """Open a recorded sequence in any of the layouts of this module's docstring."""
    path = Path(path)
    if not path.exists():
        raise SequenceError(path, "no such file or folder")
    from lidarplace.scans import rosbag

    if rosbag.is_bag(path):
        return rosbag.read_bag(path, topic)
    if not path.is_dir():
        raise SequenceError(path, "is a file; expected a sequence folder or a ROS bag")
    if (path / "velodyne").is_dir():
        return _open_kitti(path)
    if (path / "Scans").is_dir():
        return _open_hku(path)
    if (path / "poses.csv").is_file():
        return _open_csv(path)
    raise SequenceError(path, "is not a known sequence layout: expected velodyne/ (KITTI), Scans/ (FAST-LIO "
                              "keyframes), a folder of scans with poses.csv, or a ROS bag")


def write_sequence(
    path: str | os.PathLike,
    scans: Iterable[np.ndarray],
    poses: np.ndarray | None = None,
    times: np.ndarray | None = None,
    scan_format: str = "kitti",
) -> int:
    """Write a sequence in the KITTI odometry layout; poses.txt holds world_T_lidar. Returns the frame count."""
    path = Path(path)
    writers = {"kitti": (".bin", write_kitti_bin), "pcd": (".pcd", write_pcd)}
    if scan_format not in writers:
        raise ValueError(f"unknown scan format {scan_format!r}; expected one of {', '.join(writers)}")
    suffix, write = writers[scan_format]
    folder = path / "velodyne"
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    for count, points in enumerate(scans, start=1):
        write(folder / f"{count - 1:06d}{suffix}", points, sync=False)
    os.sync()  # one flush for every frame instead of an fsync per file
    for name, values in (("poses", poses), ("times", times)):
        if values is not None and len(values) != count:
            raise ValueError(f"{len(values)} {name} for {count} scans; expected one each")
    if poses is not None:
        write_kitti_poses(path / "poses.txt", check_poses(poses))
    if times is not None:
        write_times(path / "times.txt", times)
    return count


def slice_sequence(sequence: Sequence, out: str | os.PathLike, start: float = 0.0, until: float | None = None,
                   progress: bool = False) -> dict:
    """Write the frames from `start` to before `until` seconds after the first frame, with their poses and
    times, as a new sequence in the KITTI layout (whole or not at all). Returns which frames it took."""
    out = Path(out)
    if sequence.times is None:
        raise SequenceError(sequence.path, "has no times; slicing by time needs one time per frame")
    if out.exists():
        raise SequenceError(out, "exists already; expected a new folder")
    elapsed = sequence.times - sequence.times[0]
    keep = np.flatnonzero((elapsed >= start) & (elapsed < (np.inf if until is None else until)))
    if len(keep) == 0:
        window = f"{start:g} s and {until:g} s" if until is not None else f"{start:g} s and the end"
        raise SequenceError(sequence.path, f"has no frame between {window} after its first "
                                           f"(it lasts {elapsed[-1]:.1f} s)")
    partial = out.with_name(out.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    scans = tqdm((sequence.read(int(i)).points for i in keep), total=len(keep), unit="frame",
                 desc=f"slice {sequence.name}", disable=not progress)
    write_sequence(partial, scans, None if sequence.poses is None else sequence.poses[keep], sequence.times[keep])
    partial.rename(out)
    return {"frames": len(keep), "first_frame": int(keep[0]), "last_frame": int(keep[-1]),
            "seconds": [float(elapsed[keep[0]]), float(elapsed[keep[-1]])]}
