"""`lidarplace scan ...`: look at scans and sequences."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import typer

from lidarplace.clients.errors import exit_on_input_error
from lidarplace.scans.io import FORMATS, Scan, read_scan
from lidarplace.scans.sensors import SensorProfile, get_sensor
from lidarplace.scans.sequence import open_sequence, slice_sequence

app = typer.Typer(no_args_is_help=True, help="Inspect scans and sequences, and cut sequences by time.")


def _describe(scan: Scan) -> dict:
    return {"format": scan.format, "points": len(scan), "fields": list(scan.fields), "bounds": scan.bounds(),
            "dropped_non_finite": scan.dropped}


def _sensor_fit(scan: Scan, sensor: SensorProfile) -> dict:
    """How much of the scan the sensor profile explains: points inside its range and fields of view."""
    xyz = scan.xyz.astype(np.float64)
    distance = np.linalg.norm(xyz, axis=1)
    elevation = np.arcsin(np.divide(xyz[:, 2], distance, out=np.zeros_like(distance), where=distance > 0))
    azimuth = np.abs(np.arctan2(xyz[:, 1], xyz[:, 0]))
    down, up = sensor.vertical_fov
    inside = (distance <= sensor.max_range) & (elevation >= down - 1e-3) & (elevation <= up + 1e-3)
    inside &= azimuth <= sensor.horizontal_fov / 2 + 1e-3
    return {
        "name": sensor.name,
        "description": sensor.description,
        "beams": sensor.beams,
        "vertical_fov_deg": [round(float(np.degrees(a)), 3) for a in sensor.vertical_fov],
        "horizontal_fov_deg": sensor.horizontal_fov_deg,
        "max_range_m": sensor.max_range,
        "mounting_height_m": sensor.mounting_height,
        "points_inside_profile": int(inside.sum()),
        "fraction_inside_profile": round(float(inside.mean()), 4),
    }


@app.command()
def info(
    path: Path = typer.Argument(..., help="A scan file, a sequence folder or a ROS bag."),
    format: str = typer.Option(None, help=f"Force a scan format: {', '.join(FORMATS)}."),
    sensor: str = typer.Option(None, help="Check the scan against a sensor profile (hdl64, vlp16, ...)."),
    topic: str = typer.Option(None, help="PointCloud2 topic, for a bag with several."),
) -> None:
    """Print one JSON object describing a scan, or a sequence and its first frame."""
    with exit_on_input_error():
        profile = get_sensor(sensor) if sensor else None
        if path.is_dir() or path.suffix in (".bag", ".db3", ".mcap"):
            sequence = open_sequence(path, topic=topic)
            scan = sequence.read(0)
            report = {**_describe(scan), "layout": sequence.layout, "frames": len(sequence),
                      "has_poses": sequence.poses is not None, "has_times": sequence.times is not None,
                      "described_frame": sequence.frames[0]}
            if sequence.times is not None:
                report["duration_s"] = float(sequence.times[-1] - sequence.times[0])
        else:
            scan = read_scan(path, format=format)
            report = _describe(scan)
        if profile is not None:
            report["sensor"] = _sensor_fit(scan, profile)
    typer.echo(json.dumps(report, indent=2))


@app.command(name="slice")
def slice_command(
    path: Path = typer.Argument(..., help="A sequence with times: KITTI layout, FAST-LIO keyframes, a folder of "
                                          "scans with poses.csv, or a ROS bag."),
    out: Path = typer.Option(..., help="New sequence folder (KITTI layout: velodyne/*.bin, poses.txt, times.txt)."),
    start: float = typer.Option(0.0, "--from", help="Seconds after the first frame: keep frames from here."),
    until: float = typer.Option(None, help="Seconds after the first frame: keep frames before this (default: all)."),
    topic: str = typer.Option(None, help="PointCloud2 topic, for a bag with several."),
) -> None:
    """Copy the frames of a time window of a sequence, with their poses and times, into a new sequence: for
    example the part of a drive before its revisits, to fine-tune on while the revisits stay unseen."""
    with exit_on_input_error():
        sliced = slice_sequence(open_sequence(path, topic=topic), out, start, until, progress=True)
    typer.echo(json.dumps({"out": str(out), **sliced}))
