"""Simulated LiDAR: ray patterns from sensor profiles, ray casting, range noise, dropouts and intensity.

Spinning sensors fire every beam of their elevation table at each column of a revolution, from a random
starting azimuth. The Livox-like sensor traces six rose curves whose phase advances with time, so a frame
integrates its own part of a never-repeating pattern over the frame period. Points come back in the sensor
frame (x forward, y left, z up) as float32 x, y, z, intensity, intensity in [0, 1].
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
import open3d.core as o3c

from lidarplace.scans.sensors import SensorProfile
from lidarplace.scans.synthetic.materials import REFLECTIVITY
from lidarplace.scans.synthetic.session_scene import SessionScene, raycasting_scene

FRAME_PERIOD = 0.1  # seconds of one revolution, or of one integration window of the rose pattern


@dataclass(frozen=True)
class LidarNoise:
    range_sigma: float = 0.02  # metres, Gaussian
    dropout: float = 0.03  # chance that any return is lost
    min_signal: float = 0.15  # weakest detectable reflectivity * cos(incidence) / (range / max_range)^2
    intensity_sigma: float = 0.02

    def as_dict(self) -> dict:
        return asdict(self)


def _unit(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    c = np.cos(elevation)
    return np.column_stack([c * np.cos(azimuth), c * np.sin(azimuth), np.sin(elevation)]).astype(np.float32)


@lru_cache(maxsize=8)
def _revolution(profile: SensorProfile) -> np.ndarray:
    azimuth = np.arange(profile.columns) * profile.horizontal_resolution
    elevation, azimuth = np.meshgrid(profile.elevations(), azimuth, indexing="ij")
    return _unit(azimuth.ravel(), elevation.ravel())


def rotate(vectors: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """rotation @ v for each row v of (N, 3) float32 `vectors`.

    Three matrix-vector products rather than one (N, 3) x (3, 3) product: on a busy machine the latter goes
    to a multi-threaded BLAS kernel that waits for busy cores.
    """
    rotation = np.asarray(rotation, dtype=np.float32)
    return np.stack([vectors @ row for row in rotation], axis=1)


def spinning_directions(profile: SensorProfile, start_azimuth: float) -> np.ndarray:
    """One revolution from `start_azimuth`: (beams * columns, 3) unit vectors, beam-major."""
    c, s = np.cos(start_azimuth), np.sin(start_azimuth)
    return rotate(_revolution(profile), np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))


# Rose pattern: six lasers, a sixth of a turn apart, each sweep r = |cos(k * theta)| for three of its petals
# per frame, so that a frame draws 18 petals from the centre to the edge of the field of view, as a Livox
# Avia frame does. The whole figure turns by ROSE_PRECESSION turns a second, an irrational share of a petal
# per frame, so the pattern never repeats and the covered share of the field of view grows with time.
ROSE_K = 9.0
ROSE_RATE = 1.0 / 6.0 / FRAME_PERIOD  # turns of theta a second
ROSE_PRECESSION = 0.3 * (np.sqrt(5) - 1) / 2
ROSE_LASERS = 6


def rose_directions(profile: SensorProfile, time: float) -> np.ndarray:
    """The points_per_frame directions fired in [time, time + FRAME_PERIOD)."""
    per_laser = profile.points_per_frame // ROSE_LASERS
    t = time + np.arange(per_laser) * (FRAME_PERIOD / per_laser)
    theta = 2 * np.pi * ROSE_RATE * t[None, :] + (2 * np.pi / ROSE_LASERS) * np.arange(ROSE_LASERS)[:, None]
    radius = np.abs(np.cos(ROSE_K * theta))
    turn = theta + 2 * np.pi * ROSE_PRECESSION * t[None, :]
    down, up = profile.vertical_fov
    azimuth = (radius * np.cos(turn)).ravel() * profile.horizontal_fov / 2
    elevation = (radius * np.sin(turn)).ravel() * (up - down) / 2 + (up + down) / 2
    return _unit(azimuth, elevation)


def directions(profile: SensorProfile, time: float, rng: np.random.Generator) -> np.ndarray:
    if profile.pattern == "rose":
        return rose_directions(profile, time)
    if profile.pattern == "spinning":
        return spinning_directions(profile, rng.uniform(0, 2 * np.pi))
    raise ValueError(f"sensor {profile.name}: unknown scan pattern {profile.pattern!r}; expected spinning or rose")


@dataclass
class Hits:
    distance: np.ndarray  # (R,) float32, inf where nothing was hit
    normal: np.ndarray  # (R, 3) float32, world frame
    material: np.ndarray  # (R,) int32, -1 where nothing was hit


def _cast(scene, origin: np.ndarray, directions: np.ndarray) -> dict:
    rays = np.empty((len(directions), 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = directions
    return scene.cast_rays(o3c.Tensor.from_numpy(rays))  # shares `rays`, alive until the cast returns


AZIMUTH_BINS = 3600


def _towards(rays: np.ndarray, origin: np.ndarray, centres: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """Which rays (R, 3) point, in azimuth, at one of the circles of radius `reach` around `centres` (M, 2);
    looked up in a table of 0.1 degree azimuth bins, widened by a bin on each side."""
    offset = centres - origin[:2]
    gap = np.linalg.norm(offset, axis=1)
    if np.any(gap <= reach):
        return np.ones(len(rays), bool)
    middle = np.arctan2(offset[:, 1], offset[:, 0])
    half = np.arcsin(reach / gap)
    scale = AZIMUTH_BINS / (2 * np.pi)
    table = np.zeros(AZIMUTH_BINS, bool)
    for low, high in zip(np.floor((middle - half) * scale) - 1, np.ceil((middle + half) * scale) + 1, strict=True):
        table[np.arange(int(low), int(high) + 1) % AZIMUTH_BINS] = True
    azimuth = np.arctan2(rays[:, 1], rays[:, 0])
    return table[(np.floor(azimuth * scale).astype(np.int64)) % AZIMUTH_BINS]


def cast(session: SessionScene, origin: np.ndarray, rays_world: np.ndarray, time: float) -> Hits:
    """Nearest hits of rays (R, 3) from `origin` against the session's scene and its movers at `time`."""
    return cast_movers(session, origin, rays_world, time, cast_static(session, origin, rays_world))


def cast_static(session: SessionScene, origin: np.ndarray, rays_world: np.ndarray) -> Hits:
    hit = _cast(session.scene, origin, rays_world)
    distance = hit["t_hit"].numpy()
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    found = np.isfinite(distance)
    material = np.full(len(distance), -1, np.int32)
    material[found] = session.mesh.materials[prim[found]]
    return Hits(distance, hit["primitive_normals"].numpy(), material)


def cast_movers(session: SessionScene, origin: np.ndarray, rays_world: np.ndarray, time: float, hits: Hits) -> Hits:
    """`hits` with the movers at `time` put in where they are nearer (in place)."""
    moving, centres, reach = session.moving_mesh(time, origin)
    if moving.triangle_count == 0:
        return hits
    # Only rays that point at a mover and get as far as the nearest one can hit a mover.
    nearest = (np.linalg.norm(centres - origin[:2], axis=1) - reach).min()
    far = np.flatnonzero(_towards(rays_world, origin, centres, reach) & (hits.distance > nearest))
    near = _cast(raycasting_scene(moving), origin, rays_world[far])
    t = near["t_hit"].numpy()
    nearer = t < hits.distance[far]
    which = far[nearer]
    hits.distance[which] = t[nearer]
    hits.normal[which] = near["primitive_normals"].numpy()[nearer]
    hits.material[which] = moving.materials[near["primitive_ids"].numpy()[nearer].astype(np.int64)]
    return hits


def simulate_scan(session: SessionScene, profile: SensorProfile, pose: np.ndarray, time: float,
                  rng: np.random.Generator, noise: LidarNoise = LidarNoise()) -> np.ndarray:
    """One frame from the sensor at `pose` (world_T_sensor): (N, 4) float32 points in the sensor frame."""
    sensor_rays = directions(profile, time, rng)
    world_rays = rotate(sensor_rays, pose[:3, :3])
    hits = cast(session, pose[:3, 3], world_rays, time)
    return returns(hits, sensor_rays, world_rays, profile, rng, noise)


def returns(hits: Hits, sensor_rays: np.ndarray, world_rays: np.ndarray, profile: SensorProfile,
            rng: np.random.Generator, noise: LidarNoise) -> np.ndarray:
    """The points a sensor reports for its rays' hits: range noise, weak and random dropouts, intensity."""
    count = len(sensor_rays)
    incidence = np.abs(np.einsum("ij,ij->i", hits.normal, world_rays))
    reflectivity = REFLECTIVITY[np.maximum(hits.material, 0)]
    distance = hits.distance + noise.range_sigma * rng.standard_normal(count, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        strong = reflectivity * incidence >= noise.min_signal * (hits.distance / profile.max_range) ** 2
    kept = np.flatnonzero(np.isfinite(hits.distance) & (distance >= profile.min_range)
                          & (distance <= profile.max_range) & strong
                          & (rng.random(count, dtype=np.float32) >= noise.dropout))
    # Intensity as the sensors report it: a compressed (square-root) measure of the returned energy.
    intensity = np.sqrt(reflectivity[kept] * (0.5 + 0.5 * incidence[kept]))
    intensity += noise.intensity_sigma * rng.standard_normal(len(kept), dtype=np.float32)
    points = np.empty((len(kept), 4), np.float32)
    points[:, :3] = sensor_rays[kept] * distance[kept, None]
    points[:, 3] = np.clip(intensity, 0.0, 1.0)
    return points
