"""Which sensor profile a scan or a sequence comes from, read from the data rather than assumed.

A sequence names its sensor where it can (`world.json` of a simulated map, beside or above the sequence);
otherwise the scans' own geometry decides: how much of the azimuth they cover (a spinning sensor all of it, a
Livox Avia about 70 degrees), the elevations of their lowest and highest returns against each profile's
vertical field of view, and the number of rings (a `ring` or `laser_id` field; without one, the peaks of the
elevation histogram break a tie, since real sensors' beams are not where the data sheet puts them). Where no
profile or more than one fits, the caller is told to name it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lidarplace.scans.errors import InputError
from lidarplace.scans.io import Scan
from lidarplace.scans.sensors import SENSORS, SensorProfile

SECTORS = 72  # 5-degree azimuth sectors
RING_FIELDS = ("ring", "laser_id", "laser", "channel")


class SensorInferenceError(InputError):
    pass


def scan_geometry(points: np.ndarray) -> dict:
    """Elevation of the lowest and highest returns (0.5th and 99.5th percentiles, degrees), the share of the
    5-degree azimuth sectors holding points, the 99th percentile of the azimuth off straight ahead, and every
    point's elevation."""
    xyz = np.asarray(points, np.float64)[:, :3]
    distance = np.linalg.norm(xyz, axis=1)
    keep = distance > 0.5
    xyz, distance = xyz[keep], distance[keep]
    if len(xyz) < 100:
        raise SensorInferenceError("<scan>", f"{len(xyz)} points beyond 0.5 m; too few to tell its sensor")
    elevation = np.degrees(np.arcsin(xyz[:, 2] / distance))
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    counts = np.bincount(((azimuth + 180.0) / (360.0 / SECTORS)).astype(int).clip(0, SECTORS - 1),
                         minlength=SECTORS)
    return {"elevation_low_deg": float(np.percentile(elevation, 0.5)),
            "elevation_high_deg": float(np.percentile(elevation, 99.5)),
            "azimuth_coverage": float(np.mean(counts >= max(1, 0.001 * len(xyz)))),
            "azimuth_abs_p99_deg": float(np.percentile(np.abs(azimuth), 99.0)),
            "elevations": elevation}


def ring_field_count(scan: Scan) -> int | None:
    """Distinct values of the scan's ring field, if it has one."""
    for name in RING_FIELDS:
        if name in scan.extra:
            return int(len(np.unique(scan.extra[name])))
    return None


def elevation_peaks(elevations: np.ndarray) -> int:
    """Peaks of the elevation histogram (0.05 deg bins): the rings of a spinning sensor, roughly."""
    histogram, _ = np.histogram(elevations, bins=np.arange(-45.0, 45.0, 0.05))
    smooth = np.convolve(histogram, np.ones(3) / 3.0, mode="same")
    floor = 0.25 * np.percentile(smooth[smooth > 0], 90) if (smooth > 0).any() else 0.0
    peaks = (smooth[1:-1] > smooth[:-2]) & (smooth[1:-1] >= smooth[2:]) & (smooth[1:-1] > floor)
    return int(peaks.sum())


def fits(geometry: dict, profile: SensorProfile, rings: int | None = None) -> str | None:
    """None if the geometry fits the profile, else what does not."""
    down, up = np.degrees(profile.vertical_fov)
    low, high = geometry["elevation_low_deg"], geometry["elevation_high_deg"]
    if profile.pattern == "spinning":
        if geometry["azimuth_coverage"] < 0.75:
            return (f"its points cover {geometry['azimuth_coverage']:.0%} of the azimuth; a {profile.name} sees all "
                    "around")
        # the top beams may see only sky, so the highest return may fall short of the field of view's top
        # and the bottom beams may be hidden by the platform
        if not (down - 2.0 <= low <= down + 8.0 and up - max(4.0, 0.3 * (up - down)) <= high <= up + 2.0):
            return (f"its returns span {low:.1f} to {high:.1f} deg of elevation; a {profile.name} sees "
                    f"{down:.1f} to {up:.1f} deg")
        if rings is not None and abs(rings - profile.beams) > 0.25 * profile.beams:
            return f"it has about {rings} rings; a {profile.name} has {profile.beams}"
        return None
    half = np.degrees(profile.horizontal_fov) / 2.0
    if geometry["azimuth_abs_p99_deg"] > half + 5.0:
        return (f"its points reach {geometry['azimuth_abs_p99_deg']:.0f} deg of azimuth off straight ahead; a "
                f"{profile.name} sees +-{half:.0f} deg")
    if low < down - 2.0 or high > up + 2.0:
        return (f"its returns span {low:.1f} to {high:.1f} deg of elevation; a {profile.name} sees {down:.1f} to "
                f"{up:.1f} deg")
    return None


def scan_mismatch(points: np.ndarray, profile: SensorProfile) -> str | None:
    """None if one scan could come from the profile's sensor (fields of view only), else why not."""
    return fits(scan_geometry(points), profile)


def _named_sensor(path: Path) -> str | None:
    for folder in (path, path.parent):
        world = folder / "world.json"
        if world.is_file():
            try:
                name = json.loads(world.read_text()).get("sensor")
            except (json.JSONDecodeError, AttributeError):
                return None
            if name in SENSORS:
                return name
    return None


def infer_sensor(sequence, frames: int = 3) -> str:
    """The profile name of a sequence's sensor: as its world.json names it, else the one profile that fits a
    few of its frames (first, middle, last); refused with the reasons where none or several fit."""
    named = _named_sensor(Path(sequence.path))
    if named is not None:
        return named
    chosen = sorted({0, len(sequence) // 2, len(sequence) - 1})[:frames]
    votes, reasons, peaks = {name: 0 for name in SENSORS}, {}, []
    for index in chosen:
        scan = sequence.read(index)
        geometry = scan_geometry(scan.xyz)
        rings = ring_field_count(scan)
        peaks.append(elevation_peaks(geometry["elevations"]))
        for name, profile in SENSORS.items():
            problem = fits(geometry, profile, rings if profile.pattern == "spinning" else None)
            if problem is None:
                votes[name] += 1
            else:
                reasons.setdefault(name, problem)
    fitting = [name for name, count in votes.items() if count * 2 > len(chosen)]
    if len(fitting) > 1:
        gaps = {name: abs(np.log(max(np.median(peaks), 1.0) / max(SENSORS[name].beams, 1))) for name in fitting}
        nearest = min(gaps, key=gaps.get)
        if all(gaps[nearest] + np.log(1.5) < gap for name, gap in gaps.items() if name != nearest):
            fitting = [nearest]
    if len(fitting) == 1:
        return fitting[0]
    if fitting:
        raise SensorInferenceError(sequence.path, f"its scans fit the sensor profiles {', '.join(fitting)}; "
                                   "name the sensor (--sensor NAME)")
    why = "; ".join(f"not {name}: {reason}" for name, reason in reasons.items())
    raise SensorInferenceError(sequence.path, f"its scans fit no sensor profile ({why}); name the sensor "
                               "(--sensor NAME) or add a world.json with a 'sensor' entry")
