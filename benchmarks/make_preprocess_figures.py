"""Draw the pictures of docs/preprocessing.md from the real scans in ../shared/data.

    .venv/bin/python benchmarks/make_preprocess_figures.py [--data ../shared/data] [--out docs/img]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from lidarplace.models.bspr import BSPR_PREPROCESS
from lidarplace.scans.io import read_scan
from lidarplace.scans.preprocess import ground_mask
from lidarplace.scans.projections import bev_density, bev_max_height, polar_image, range_image
from lidarplace.scans.sensors import get_sensor
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.submap import sequence_submap

KITTI_SCAN = "real/kitti00/000094.bin"
LIVOX_SEQUENCE = "real/hku_1"
LIVOX_FRAME = 150
SUBMAP_FRAMES = 10


def _show(axis, image, title, extent=None, **options):
    shown = axis.imshow(image, extent=extent, interpolation="nearest", **options)
    axis.set_title(title)
    plt.colorbar(shown, ax=axis, fraction=0.046, pad=0.02)


def _bev_axes(extent: float) -> list[float]:
    # imshow extent (left, right, bottom, top) in metres: columns run from +y to -y, rows from +x to -x.
    return [extent, -extent, -extent, extent]


def bev_figure(points: np.ndarray, height_offset: float, extent: float, resolution: float, title: str, path: Path):
    figure, axes = plt.subplots(1, 2, figsize=(13, 6))
    density = bev_density(points, extent, resolution)
    _show(axes[0], np.log1p(density), f"{title}: BEV density, log(1 + points)", _bev_axes(extent), cmap="magma")
    height = bev_max_height(points, extent, resolution, height_offset=height_offset, empty=np.nan)
    _show(axes[1], height, f"{title}: BEV max height above ground (m)", _bev_axes(extent), cmap="viridis",
          vmin=0, vmax=np.nanpercentile(height, 99))
    for axis in axes:
        axis.set_xlabel("y (m), left is +y")
        axis.set_ylabel("x (m), forward is up")
    figure.suptitle(f"{extent:g} m either side at {resolution:g} m per pixel; sensor at the centre")
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def range_figure(rows: list[tuple[str, np.ndarray, str]], path: Path, width_inches: float):
    figure, axes = plt.subplots(len(rows), 2, figsize=(width_inches, 2.2 + 2.2 * len(rows)), squeeze=False)
    for (title, points, sensor), (range_axis, intensity_axis) in zip(rows, axes, strict=True):
        image = range_image(points, sensor)
        ranges = np.where(image[0] > 0, image[0], np.nan)
        _show(range_axis, ranges, f"{title}: range (m), {image.shape[1]} x {image.shape[2]}", cmap="turbo",
              aspect="auto")
        _show(intensity_axis, np.where(image[0] > 0, image[1], np.nan), f"{title}: intensity", cmap="gray",
              aspect="auto")
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def ground_figure(scans: list[tuple[str, np.ndarray, float]], path: Path):
    figure, axes = plt.subplots(len(scans), 3, figsize=(18, 5.5 * len(scans)), squeeze=False)
    for (title, points, extent), (before, after, side) in zip(scans, axes, strict=True):
        ground = ground_mask(points)
        for axis, shown, name in ((before, np.ones(len(points), bool), "before"), (after, ~ground, "after")):
            axis.scatter(points[shown, 1], points[shown, 0], c=points[shown, 2], s=0.3, cmap="viridis",
                         vmin=np.percentile(points[:, 2], 1), vmax=np.percentile(points[:, 2], 99))
            axis.set_title(f"{title}: {name} ground removal, {shown.sum()} points (colour = z)")
            axis.set_xlim(extent, -extent)
            axis.set_ylim(-extent, extent)
            axis.set_aspect("equal")
            axis.set_xlabel("y (m)")
            axis.set_ylabel("x (m)")
        side.scatter(points[~ground, 0], points[~ground, 2], s=0.3, c="tab:blue", label="kept")
        side.scatter(points[ground, 0], points[ground, 2], s=0.3, c="tab:red", label="ground")
        side.set_xlim(max(-extent, points[:, 0].min()), extent)
        side.set_ylim(*np.percentile(points[:, 2], [0.1, 99.9]) + [-0.5, 0.5])
        side.set_title(f"{title}: side view, {ground.sum()} ground points in red")
        side.set_xlabel("x (m)")
        side.set_ylabel("z (m)")
        side.legend(markerscale=20, loc="upper right")
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)


def polar_figure(panels: list[tuple[str, np.ndarray]], ring_label: str, path: Path):
    """Two polar images side by side, each (title, image)."""
    figure, axes = plt.subplots(1, 2, figsize=(14, 3.6))
    for axis, (title, image) in zip(axes, panels, strict=True):
        _show(axis, image, title, cmap="viridis", aspect="auto")
        axis.set_xlabel("sector")
        axis.set_ylabel(ring_label)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)


def kitti_polar_panels(points: np.ndarray, height_offset: float) -> list[tuple[str, np.ndarray]]:
    return [(f"KITTI polar {reduction}: 20 rings (rows, 0-80 m) x 60 sectors (-pi..pi)",
             polar_image(points, reduction=reduction, height_offset=height_offset))
            for reduction in ("max-height", "density")]


def livox_polar_panels(points: np.ndarray, fov_deg: float) -> list[tuple[str, np.ndarray]]:
    """bspr's polar density grid over a Livox scan, all around and across the sensor's view."""
    rings, sectors = BSPR_PREPROCESS["rings"], BSPR_PREPROCESS["sectors"]
    panels = []
    for fov in (360.0, fov_deg):
        image = np.log1p(polar_image(points, rings=rings, sectors=sectors, max_range=BSPR_PREPROCESS["polar_range"],
                                     reduction="density", fov_deg=fov))
        span = "-180..180 deg" if fov == 360 else f"{-fov / 2:g}..{fov / 2:g} deg"
        panels.append((f"hku_1 keyframe {LIVOX_FRAME}, log(1 + count): {sectors} sectors over {span}, "
                       f"{np.count_nonzero(image.any(axis=0))} filled", image))
    return panels


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "img")
    arguments = parser.parse_args()
    plt.switch_backend("Agg")
    arguments.out.mkdir(parents=True, exist_ok=True)
    hdl64, avia = get_sensor("hdl64"), get_sensor("livox-avia")

    kitti = read_scan(arguments.data / KITTI_SCAN).points
    livox_sequence = open_sequence(arguments.data / LIVOX_SEQUENCE)
    keyframe = livox_sequence.read(LIVOX_FRAME).points
    submap = sequence_submap(livox_sequence, LIVOX_FRAME, SUBMAP_FRAMES, voxel_size=0.05)

    bev_figure(kitti, hdl64.mounting_height, 40.0, 0.4, "KITTI 00/000094", arguments.out / "preprocess_bev_kitti.png")
    bev_figure(submap, avia.mounting_height, 20.0, 0.2, f"hku_1 submap of {SUBMAP_FRAMES} frames",
               arguments.out / "preprocess_bev_livox.png")
    range_figure([("KITTI 00/000094, hdl64", kitti, "hdl64")], arguments.out / "preprocess_range_kitti.png", 20)
    range_figure(
        [(f"hku_1 keyframe {LIVOX_FRAME}", keyframe, "livox-avia"),
         (f"hku_1 submap of frames {LIVOX_FRAME - SUBMAP_FRAMES + 1}-{LIVOX_FRAME}", submap, "livox-avia")],
        arguments.out / "preprocess_range_livox.png", 12,
    )
    ground_figure(
        [("KITTI 00/000094", kitti, 40.0),
         (f"hku_1 keyframe {LIVOX_FRAME}", keyframe, 15.0)],
        arguments.out / "preprocess_ground.png",
    )
    polar_figure(kitti_polar_panels(kitti, hdl64.mounting_height), "ring", arguments.out / "preprocess_polar_kitti.png")
    ring_metres = BSPR_PREPROCESS["polar_range"] / BSPR_PREPROCESS["rings"]
    polar_figure(livox_polar_panels(keyframe, avia.horizontal_fov_deg), f"ring ({ring_metres:g} m each)",
                 arguments.out / "preprocess_polar_livox.png")
    for path in sorted(arguments.out.glob("preprocess_*.png")):
        print(path)


if __name__ == "__main__":
    main()
