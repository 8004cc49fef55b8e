"""Point-cloud preprocessing: cropping, voxelising, ground removal, sampling, normalisation.

Every function takes a float32 array of shape (N, 3) (x, y, z) or (N, 4) (x, y, z, intensity) in the sensor
frame (x forward, z up, metres) and returns new arrays; nothing is changed in place. Extra columns after xyz
(intensity) travel with their points.

Each function checks its cloud with `lidarplace.scans.cloud.as_cloud` (CloudError for a bad one), unless
called with `check_input=False` by code that has checked it already (an encoder after its entry check): inside,
a cloud is trusted, not checked again.
"""

from __future__ import annotations

import numpy as np

from lidarplace.scans.cloud import CloudError, as_cloud


def _positive(value: float, name: str) -> float:
    value = float(value)
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number; got {value}")
    return value


def _interval(low: float, high: float, name: str) -> tuple[float, float]:
    low, high = float(low), float(high)
    if np.isnan(low) or np.isnan(high) or low >= high:
        raise ValueError(f"{name} must satisfy min < max; got min={low}, max={high}")
    return low, high


def crop_range(points: np.ndarray, min_range: float = 0.0, max_range: float = np.inf, *,
               check_input: bool = True) -> np.ndarray:
    """Keep the points whose 3-D distance from the sensor lies in [min_range, max_range]."""
    if check_input:
        points = as_cloud(points)
    low, high = _interval(min_range, max_range, "range crop")
    squared = np.einsum("ij,ij->i", points[:, :3], points[:, :3])
    return points[(squared >= low * low) & (squared <= high * high)]


def crop_height(points: np.ndarray, z_min: float = -np.inf, z_max: float = np.inf, *,
                check_input: bool = True) -> np.ndarray:
    """Keep the points with z in [z_min, z_max]."""
    if check_input:
        points = as_cloud(points)
    low, high = _interval(z_min, z_max, "height crop")
    return points[(points[:, 2] >= low) & (points[:, 2] <= high)]


def voxel_downsample(points: np.ndarray, voxel_size: float, *, check_input: bool = True) -> np.ndarray:
    """Replace the points of each occupied voxel by their mean (xyz and intensity alike).

    Voxels are anchored at the origin (voxel i spans [i * size, (i + 1) * size) on each axis), so two clouds in
    the same frame share voxel boundaries. The output is ordered by voxel key, which makes it deterministic.
    """
    if check_input:
        points = as_cloud(points)
    size = _positive(voxel_size, "voxel_size")
    keys = np.floor(points[:, :3] / size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    if np.prod(dims.astype(np.float64)) >= 2.0**62:
        raise CloudError("points", f"span {dims.tolist()} voxels of {size} m, too many to number; "
                                   "crop the cloud or choose larger voxels")
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.stack(
        [np.bincount(inverse, weights=points[:, c], minlength=len(counts)) for c in range(points.shape[1])],
        axis=1,
    )
    return (sums / counts[:, None]).astype(np.float32)


def fit_ground_plane(
    points: np.ndarray,
    distance: float = 0.2,
    max_tilt: float = np.deg2rad(15.0),
    hypotheses: int = 512,
    low_fraction: float = 0.25,
    scored_points: int = 4096,
    seed: int = 0,
    *,
    check_input: bool = True,
) -> np.ndarray | None:
    """Fit the ground as the near-horizontal plane below the sensor with the most points near it (RANSAC).

    Hypotheses are planes through three random points of the lowest ``low_fraction`` of the cloud (by z);
    all of them are scored at once by their number of points within ``distance``, counted on a random
    subset of ``scored_points`` points. A plane whose normal leans more than ``max_tilt`` from the z axis,
    or that passes above the sensor, is refused, so neither a wall nor a ceiling can win. The winner is
    refined by a least-squares fit to its inliers. Returns (a, b, c, d) with a unit normal pointing up
    (c > 0), so that a x + b y + c z + d is the height above the ground; None if no hypothesis qualifies
    (a scan that sees no ground).
    """
    xyz = (as_cloud(points) if check_input else points)[:, :3].astype(np.float64)
    distance = _positive(distance, "distance")
    if not 0 < low_fraction <= 1:
        raise ValueError(f"low_fraction must be in (0, 1]; got {low_fraction}")
    rng = np.random.default_rng(seed)
    low = xyz[xyz[:, 2] <= np.quantile(xyz[:, 2], low_fraction)]
    triplets = low[rng.integers(0, len(low), size=(hypotheses, 3))]
    normals = np.cross(triplets[:, 1] - triplets[:, 0], triplets[:, 2] - triplets[:, 0])
    lengths = np.linalg.norm(normals, axis=1)
    normals = normals / np.where(lengths > 0, lengths, 1.0)[:, None]
    normals *= np.where(normals[:, 2] < 0, -1.0, 1.0)[:, None]
    offsets = -np.einsum("ij,ij->i", normals, triplets[:, 0])
    allowed = (lengths > 0) & (normals[:, 2] >= np.cos(max_tilt)) & (offsets > 0)
    if not allowed.any():
        return None
    normals, offsets = normals[allowed], offsets[allowed]
    scored = xyz[rng.choice(len(xyz), size=min(scored_points, len(xyz)), replace=False)].astype(np.float32)
    heights = scored @ normals.T.astype(np.float32) + offsets.astype(np.float32)
    best = int(np.argmax((np.abs(heights) < distance).sum(axis=0)))
    near = np.abs(xyz @ normals[best] + offsets[best]) < distance
    centre = xyz[near].mean(axis=0)
    normal = np.linalg.svd(xyz[near] - centre, full_matrices=False)[2][-1]
    normal = normal if normal[2] > 0 else -normal
    return np.append(normal, -normal @ centre)


def ground_mask(points: np.ndarray, distance: float = 0.2, seed: int = 0, *, check_input: bool = True,
                **fit_options) -> np.ndarray:
    """Boolean (N,) mask of ground points: those within ``distance`` of the fitted ground plane.

    All False when no ground plane is found. ``fit_options`` go to :func:`fit_ground_plane`.
    """
    if check_input:
        points = as_cloud(points)
    plane = fit_ground_plane(points, distance=distance, seed=seed, check_input=False, **fit_options)
    if plane is None:
        return np.zeros(len(points), dtype=bool)
    return np.abs(points[:, :3].astype(np.float64) @ plane[:3] + plane[3]) < distance


def remove_ground(points: np.ndarray, distance: float = 0.2, seed: int = 0, *, check_input: bool = True,
                  **fit_options) -> np.ndarray:
    """The points that are not ground (see :func:`ground_mask`)."""
    if check_input:
        points = as_cloud(points)
    return points[~ground_mask(points, distance=distance, seed=seed, check_input=False, **fit_options)]


def _sample_count(count: int) -> int:
    if isinstance(count, bool) or not isinstance(count, int | np.integer) or count <= 0:
        raise ValueError(f"sample count must be a positive integer; got {count!r}")
    return int(count)


def random_sample(points: np.ndarray, count: int, seed: int = 0, *, check_input: bool = True) -> np.ndarray:
    """Exactly ``count`` points drawn without replacement; with fewer points, all of them repeated in turn."""
    if check_input:
        points = as_cloud(points)
    count = _sample_count(count)
    order = np.random.default_rng(seed).permutation(len(points))
    return points[np.resize(order, count)]


def farthest_point_indices(points: np.ndarray, count: int, seed: int = 0, *, check_input: bool = True
                           ) -> np.ndarray:
    """Indices, ascending, of ``min(count, N)`` points chosen by farthest-point sampling from a seeded random
    start.

    open3d samples (half the time of a vectorised numpy loop on a 6k-point KITTI cloud, the same points) but
    returns points, not indices, so each point's index travels through it as its normal.
    """
    import open3d as o3d  # here, not at import: open3d takes 0.85 s to load, this module 0.13 s

    xyz = (as_cloud(points) if check_input else points)[:, :3].astype(np.float64)
    count = min(_sample_count(count), len(xyz))
    start = int(np.random.default_rng(seed).integers(len(xyz)))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.normals = o3d.utility.Vector3dVector(np.repeat(np.arange(len(xyz), dtype=np.float64)[:, None], 3, axis=1))
    return np.asarray(cloud.farthest_point_down_sample(count, start).normals)[:, 0].astype(np.int64)


def farthest_point_sample(points: np.ndarray, count: int, seed: int = 0, *, check_input: bool = True
                          ) -> np.ndarray:
    """Exactly ``count`` points by farthest-point sampling; with fewer points, all of them repeated in turn."""
    if check_input:
        points = as_cloud(points)
    return points[np.resize(farthest_point_indices(points, count, seed, check_input=False), _sample_count(count))]


def normalize_to_unit_sphere(points: np.ndarray, *, check_input: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Centre the cloud on its centroid and scale it so that the farthest point lies on the unit sphere.

    Returns the normalised cloud (intensity unchanged) and the 4x4 float64 transform T with
    ``[x', y', z', 1] = T @ [x, y, z, 1]``; ``np.linalg.inv(T)`` maps back.
    """
    if check_input:
        points = as_cloud(points)
    xyz = points[:, :3].astype(np.float64)
    centre = xyz.mean(axis=0)
    radius = np.linalg.norm(xyz - centre, axis=1).max()
    if radius == 0:
        raise CloudError("points", "all points coincide; cannot scale them to the unit sphere")
    transform = np.eye(4)
    transform[:3, :3] /= radius
    transform[:3, 3] = -centre / radius
    out = points.copy()
    out[:, :3] = (xyz - centre) / radius
    return out, transform


def transform_points(points: np.ndarray, transform: np.ndarray, *, check_input: bool = True) -> np.ndarray:
    """Apply a 4x4 rigid transform to the xyz of a cloud (computed in float64); intensity unchanged."""
    if check_input:
        points = as_cloud(points)
    transform = np.asarray(transform, dtype=np.float64)
    if transform.shape != (4, 4) or not np.isfinite(transform).all():
        raise ValueError(f"transform must be a finite 4x4 matrix; got shape {transform.shape}")
    out = points.copy()
    out[:, :3] = points[:, :3].astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
    return out


def roll_pitch_rotation(roll: float, pitch: float) -> np.ndarray:
    """R = Ry(pitch) @ Rx(roll): the sensor's attitude relative to the gravity-aligned frame of same yaw."""
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    return ry @ rx


def roll_pitch_from_rotation(rotation: np.ndarray) -> tuple[float, float]:
    """Roll and pitch of a rotation written as Rz(yaw) @ Ry(pitch) @ Rx(roll) (e.g. world_R_sensor of a pose)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"rotation must be a 3x3 or 4x4 matrix; got shape {rotation.shape}")
    roll = np.arctan2(rotation[2, 1], rotation[2, 2])
    pitch = -np.arcsin(np.clip(rotation[2, 0], -1.0, 1.0))
    return float(roll), float(pitch)


def gravity_align(points: np.ndarray, roll: float, pitch: float) -> np.ndarray:
    """Rotate a cloud taken with the given roll and pitch (radians) into the level frame of the same yaw."""
    transform = np.eye(4)
    transform[:3, :3] = roll_pitch_rotation(roll, pitch)
    return transform_points(points, transform)
