"""Named LiDAR sensor profiles.

A profile holds what the projections and the simulator need to know about a sensor: its beams, fields of
view, range limits and the height at which it is usually mounted. Angles are radians inside the code; the
tables below are written in degrees, as the data sheets give them, and converted once.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np


@dataclass(frozen=True)
class SensorProfile:
    name: str
    description: str
    pattern: str  # "spinning" (rotating multi-beam) or "rose" (Livox-like non-repetitive)
    beam_elevations: tuple[float, ...]  # radians, top beam first; empty for non-repetitive sensors
    vertical_fov: tuple[float, float]  # (down, up) in radians, down negative
    horizontal_fov: float  # radians; 2*pi for a spinning sensor
    horizontal_resolution: float  # radians between firings of one beam (spinning) or nominal spacing
    max_range: float  # metres
    min_range: float  # metres
    mounting_height: float  # metres above the ground on its usual platform
    points_per_frame: int  # nominal number of returns per frame

    @property
    def beams(self) -> int:
        return len(self.beam_elevations)

    @property
    def horizontal_fov_deg(self) -> float:
        """The horizontal field of view in degrees, to the thousandth (360.0 for a spinning sensor)."""
        return round(float(np.degrees(self.horizontal_fov)), 3)

    @property
    def columns(self) -> int:
        """Firings per revolution (width of a full range image)."""
        return int(round(self.horizontal_fov / self.horizontal_resolution))

    def elevations(self) -> np.ndarray:
        return np.asarray(self.beam_elevations, dtype=np.float64)


def _deg(values) -> tuple[float, ...]:
    return tuple(float(v) for v in np.deg2rad(np.asarray(values, dtype=np.float64)))


# HDL-64E S2: two blocks of 32 lasers. Upper block from +2.0 to -8.33 deg, lower block from -8.83 to
# -24.33 deg, each evenly spaced (the values of the manufacturer's nominal calibration, as used by
# simulators such as CARLA and by KITTI range-image work).
_HDL64_UPPER = np.linspace(2.0, -8.33, 32)
_HDL64_LOWER = np.linspace(-8.83, -24.33, 32)
# HDL-32E: 32 lasers from +10.67 to -30.67 deg, 1.33 deg apart.
_HDL32 = np.linspace(10.67, -30.67, 32)
# VLP-16: 16 lasers from +15 to -15 deg, 2 deg apart.
_VLP16 = np.linspace(15.0, -15.0, 16)
# OS1-64 (gen 1): 64 beams evenly over 33.2 deg, +16.6 to -16.6.
_OS1_64 = np.linspace(16.6, -16.6, 64)

SENSORS: dict[str, SensorProfile] = {
    "hdl64": SensorProfile(
        name="hdl64",
        description="Velodyne HDL-64E (KITTI)",
        pattern="spinning",
        beam_elevations=_deg(np.concatenate([_HDL64_UPPER, _HDL64_LOWER])),
        vertical_fov=_deg([-24.9, 2.0]),
        horizontal_fov=2 * np.pi,
        horizontal_resolution=float(np.deg2rad(0.18)),
        max_range=120.0,
        min_range=2.5,
        mounting_height=1.73,
        points_per_frame=120_000,
    ),
    "hdl32": SensorProfile(
        name="hdl32",
        description="Velodyne HDL-32E (NCLT)",
        pattern="spinning",
        beam_elevations=_deg(_HDL32),
        vertical_fov=_deg([-30.67, 10.67]),
        horizontal_fov=2 * np.pi,
        horizontal_resolution=float(np.deg2rad(0.4)),
        max_range=100.0,
        min_range=1.0,
        mounting_height=1.1,
        points_per_frame=28_000,
    ),
    "vlp16": SensorProfile(
        name="vlp16",
        description="Velodyne VLP-16 Puck",
        pattern="spinning",
        beam_elevations=_deg(_VLP16),
        vertical_fov=_deg([-15.0, 15.0]),
        horizontal_fov=2 * np.pi,
        horizontal_resolution=float(np.deg2rad(0.2)),
        max_range=100.0,
        min_range=0.5,
        mounting_height=1.8,
        points_per_frame=28_800,
    ),
    "os1-64": SensorProfile(
        name="os1-64",
        description="Ouster OS1-64 (gen 1)",
        pattern="spinning",
        beam_elevations=_deg(_OS1_64),
        vertical_fov=_deg([-16.6, 16.6]),
        horizontal_fov=2 * np.pi,
        horizontal_resolution=float(2 * np.pi / 1024),
        max_range=120.0,
        min_range=0.8,
        mounting_height=1.8,
        points_per_frame=65_536,
    ),
    "livox-avia": SensorProfile(
        name="livox-avia",
        description="Livox Avia (non-repetitive rose pattern, 70.4 x 77.2 deg)",
        pattern="rose",
        beam_elevations=(),
        vertical_fov=_deg([-38.6, 38.6]),
        horizontal_fov=float(np.deg2rad(70.4)),
        horizontal_resolution=float(np.deg2rad(0.28)),
        max_range=190.0,
        min_range=1.0,
        mounting_height=1.5,
        points_per_frame=24_000,
    ),
}


# NCLT's Segway carries its HDL-32E upside down: in a z-up frame the beams look from -10.67 to +30.67 degrees.
SENSORS["hdl32-inverted"] = replace(
    SENSORS["hdl32"], name="hdl32-inverted",
    description="Velodyne HDL-32E mounted upside down, seen in a z-up frame (NCLT's Segway)",
    beam_elevations=_deg(-_HDL32[::-1]), vertical_fov=_deg([-10.67, 30.67]))


class UnknownSensorError(KeyError):
    def __str__(self) -> str:  # KeyError quotes its message; say it plainly
        return self.args[0]


def get_sensor(name: str) -> SensorProfile:
    try:
        return SENSORS[name]
    except KeyError:
        raise UnknownSensorError(
            f"unknown sensor profile {name!r}; expected one of {', '.join(sorted(SENSORS))}"
        ) from None
