"""Per-scan milliseconds of the preprocessing steps on a KITTI scan, each next to a plain numpy reference.

    .venv/bin/python benchmarks/preprocess.py [--scan ../shared/data/real/kitti00/000094.bin] [--repeats 20]

Every reference is the straightforward numpy way of doing the same job, measured in the same run; the table
says whether both give the same result. ratio = reference / project: above 1 the project's version is faster.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import open3d as o3d

from lidarplace.scans.io import read_scan
from lidarplace.scans.preprocess import (
    crop_height,
    crop_range,
    farthest_point_indices,
    fit_ground_plane,
    voxel_downsample,
)
from lidarplace.scans.projections import bev_density, bev_max_height, range_image
from lidarplace.scans.sensors import get_sensor

MAX_RANGE, Z_MIN, Z_MAX = 80.0, -3.0, 5.0
VOXEL = 0.2
EXTENT, RESOLUTION = 40.0, 0.4
SAMPLES = 1024


def reference_read(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def reference_crop(points: np.ndarray) -> np.ndarray:
    keep = np.linalg.norm(points[:, :3], axis=1) <= MAX_RANGE
    keep &= (points[:, 2] >= Z_MIN) & (points[:, 2] <= Z_MAX)
    return points[keep]


def reference_voxels(points: np.ndarray) -> np.ndarray:
    keys = np.floor(points[:, :3] / VOXEL).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), points.shape[1]))
    np.add.at(sums, inverse.ravel(), points)
    return (sums / counts[:, None]).astype(np.float32)


def open3d_voxels(points: np.ndarray) -> np.ndarray:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(np.repeat(points[:, 3:4], 3, axis=1).astype(np.float64))
    voxels = cloud.voxel_down_sample(VOXEL)
    return np.column_stack([np.asarray(voxels.points), np.asarray(voxels.colors)[:, 0]]).astype(np.float32)


def _first_per_cell(cells: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells that hold points, and for each the point with the smallest key (sorting, then group starts)."""
    order = np.lexsort((key, cells))
    sorted_cells = cells[order]
    starts = np.r_[True, sorted_cells[1:] != sorted_cells[:-1]]
    return sorted_cells[starts], order[starts]


def reference_bev(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    size = int(round(2 * EXTENT / RESOLUTION))
    x, y = points[:, 0], points[:, 1]
    inside = (x >= -EXTENT) & (x < EXTENT) & (y >= -EXTENT) & (y < EXTENT)
    kept = points[inside]
    rows = size - 1 - np.floor((kept[:, 0].astype(np.float64) + EXTENT) / RESOLUTION).astype(np.int64)
    columns = size - 1 - np.floor((kept[:, 1].astype(np.float64) + EXTENT) / RESOLUTION).astype(np.int64)
    density = np.zeros((size, size), dtype=np.float32)
    np.add.at(density, (rows, columns), 1)
    cells, highest = _first_per_cell(rows * size + columns, -kept[:, 2])
    height = np.zeros(size * size, dtype=np.float32)
    height[cells] = kept[highest, 2]
    return density, height.reshape(size, size)


def project_bev(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return bev_density(points, EXTENT, RESOLUTION), bev_max_height(points, EXTENT, RESOLUTION)


def reference_range_image(points: np.ndarray, sensor) -> np.ndarray:
    height, width = sensor.beams, sensor.columns
    down, up = sensor.vertical_fov
    xyz = points[:, :3].astype(np.float64)
    ranges = np.linalg.norm(xyz, axis=1)
    pitch = np.arcsin(xyz[:, 2] / ranges)
    yaw = np.arctan2(xyz[:, 1], xyz[:, 0])
    u = np.clip(np.floor(0.5 * (1 - yaw / np.pi) * width), 0, width - 1).astype(np.int64)
    v = np.floor((1 - (pitch - down) / (up - down)) * height)
    inside = (pitch >= down) & (pitch <= up)
    v = np.clip(v, 0, height - 1).astype(np.int64)
    # nearest at float32 precision, as the project's version: returns a micrometre apart count as a tie
    cells, nearest = _first_per_cell((v * width + u)[inside], ranges[inside].astype(np.float32))
    image = np.zeros((2, height * width), dtype=np.float32)
    image[0, cells] = ranges[inside][nearest]
    image[1, cells] = points[inside, 3][nearest]
    return image.reshape(2, height, width)


def reference_farthest_points(points: np.ndarray, count: int, seed: int) -> np.ndarray:
    xyz = points[:, :3]
    chosen = [int(np.random.default_rng(seed).integers(len(xyz)))]
    nearest = np.full(len(xyz), np.inf, dtype=np.float32)
    for _ in range(1, count):
        nearest = np.minimum(nearest, ((xyz - xyz[chosen[-1]]) ** 2).sum(axis=1))
        chosen.append(int(np.argmax(nearest)))
    return np.array(chosen)


def open3d_ground(points: np.ndarray) -> np.ndarray:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[:, :3].astype(np.float64)))
    plane, _ = cloud.segment_plane(distance_threshold=0.2, ransac_n=3, num_iterations=512)
    return np.asarray(plane)


def median_ms(project, reference, repeats: int) -> tuple[float, float]:
    """Median milliseconds of both, run in turn so that a change of load on the machine hits both alike."""
    timings = {project: [], reference: []}
    for _ in range(repeats):
        for function, spent in timings.items():
            start = time.perf_counter()
            function()
            spent.append(time.perf_counter() - start)
    return 1e3 * statistics.median(timings[project]), 1e3 * statistics.median(timings[reference])


def same(a, b, atol=1e-5) -> bool:
    a, b = (a, b) if isinstance(a, tuple) else ((a,), (b,))
    return all(x.shape == y.shape and np.allclose(x, y, atol=atol) for x, y in zip(a, b, strict=True))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default_scan = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "kitti00" / "000094.bin"
    parser.add_argument("--scan", type=Path, default=default_scan)
    parser.add_argument("--repeats", type=int, default=20)
    arguments = parser.parse_args()
    path, repeats = arguments.scan, arguments.repeats
    hdl64 = get_sensor("hdl64")

    points = read_scan(path).points
    cropped = crop_height(crop_range(points, max_range=MAX_RANGE), Z_MIN, Z_MAX)
    voxels = voxel_downsample(cropped, VOXEL)
    rows = [
        ("read", lambda: read_scan(path).points, lambda: reference_read(path), "np.fromfile"),
        ("crop range+height", lambda: crop_height(crop_range(points, max_range=MAX_RANGE), Z_MIN, Z_MAX),
         lambda: reference_crop(points), "norm + masks"),
        (f"voxelise {VOXEL} m", lambda: voxel_downsample(cropped, VOXEL), lambda: reference_voxels(cropped),
         "np.unique(axis=0) + add.at"),
        (f"voxelise {VOXEL} m", lambda: voxel_downsample(cropped, VOXEL), lambda: open3d_voxels(cropped),
         "open3d voxel_down_sample"),
        ("BEV density+height", lambda: project_bev(cropped), lambda: reference_bev(cropped), "add.at + lexsort"),
        ("range image 64x2000", lambda: range_image(points, hdl64), lambda: reference_range_image(points, hdl64),
         "lexsort nearest"),
        (f"FPS {SAMPLES} of voxels", lambda: farthest_point_indices(voxels, SAMPLES),
         lambda: np.sort(reference_farthest_points(voxels, SAMPLES, 0)), "broadcast (N, 3)"),
        ("ground plane", lambda: fit_ground_plane(points), lambda: open3d_ground(points),
         "open3d segment_plane"),
    ]
    print(f"scan {path} ({len(points)} points, {len(cropped)} after crop); median of {repeats} runs")
    print(f"{'step':<22}{'project ms':>11}{'reference ms':>14}{'ratio':>8}  {'same':<6}reference")
    for name, project, reference, reference_name in rows:
        project_ms, reference_ms = median_ms(project, reference, repeats)
        if reference_name.startswith("open3d"):
            agreement = "n/a"  # open3d anchors voxels at the cloud's minimum and samples planes differently
        else:
            agreement = "yes" if same(project(), reference()) else "NO"
        print(f"{name:<22}{project_ms:>11.2f}{reference_ms:>14.2f}{reference_ms / project_ms:>8.2f}  "
              f"{agreement:<6}{reference_name}")


if __name__ == "__main__":
    main()
