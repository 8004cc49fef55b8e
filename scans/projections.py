"""Image projections of a point cloud: Cartesian bird's-eye view, polar ring x sector, spherical range image.

Pixel conventions (all images are float32, indexed ``image[row, column]``):

* BEV (``bev_density``, ``bev_max_height``): a square of side ``2 * extent`` centred on the sensor,
  ``resolution`` metres per pixel. Row 0 is the far +x (forward) edge and column 0 the far +y (left) edge, so
  shown with ``imshow`` the sensor looks up the image with its left on the left. A point (x, y) lands in
  ``row = size - 1 - floor((x + extent) / resolution)``, ``column = size - 1 - floor((y + extent) / resolution)``;
  points outside ``[-extent, extent)`` on either axis are dropped.
* Polar (``polar_image``): row = ring over the planar range ``sqrt(x^2 + y^2)`` in ``[0, max_range)``,
  ``rings`` equal bins; column = sector over the azimuth ``atan2(y, x)`` in ``[-pi, pi)``, ``sectors`` equal
  bins, column 0 starting at -pi. Rotating a cloud by k sectors of yaw rolls the image by k columns. With a
  field of view ``fov_deg`` below 360 the sectors span ``[-fov/2, fov/2]`` (column 0 at -fov/2, to the right)
  and points outside it are dropped.
* Range image (``range_image``): APR-BiCA eqs. (2)-(3), ``u = 1/2 (1 - yaw / pi) W`` (column) and
  ``v = (1 - (pitch + f_down) / f) H`` (row), with the field of view from a sensor profile: row 0 is the top of
  the vertical field of view, column 0 is yaw = +pi (behind, to the left) and yaw = 0 (forward) is column W/2.
  For a sensor with a horizontal field of view h narrower than 2 pi the columns span that field:
  ``u = (1/2 - yaw / h) W``, which is eq. (2) when h = 2 pi.

Each image checks its cloud with `lidarplace.scans.cloud.as_cloud` (CloudError for a bad one), unless called
with `check_input=False` by code that has checked it already (an encoder after its entry check).
"""

from __future__ import annotations

import numpy as np

from lidarplace.scans.cloud import as_cloud
from lidarplace.scans.sensors import SensorProfile, get_sensor


def _pixels(extent: float, resolution: float) -> int:
    if not (np.isfinite(extent) and np.isfinite(resolution)) or extent <= 0 or resolution <= 0:
        raise ValueError(f"BEV extent and resolution must be positive; got {extent} and {resolution}")
    size = 2 * extent / resolution
    if abs(size - round(size)) > 1e-6:
        raise ValueError(f"2 * extent ({2 * extent} m) must be a whole number of {resolution} m pixels")
    return int(round(size))


def _bev_cells(points: np.ndarray, extent: float, resolution: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Flat pixel index of every point inside the BEV square, the mask of those points, and the image size."""
    size = _pixels(extent, resolution)
    x_bin = np.floor((points[:, 0].astype(np.float64) + extent) / resolution).astype(np.int64)
    y_bin = np.floor((points[:, 1].astype(np.float64) + extent) / resolution).astype(np.int64)
    inside = (x_bin >= 0) & (x_bin < size) & (y_bin >= 0) & (y_bin < size)
    rows, columns = size - 1 - x_bin[inside], size - 1 - y_bin[inside]
    return rows * size + columns, inside, size


def _max_per_cell(cells: np.ndarray, values: np.ndarray, cell_count: int, empty: float) -> np.ndarray:
    best = np.full(cell_count, -np.inf, dtype=np.float32)
    np.maximum.at(best, cells, values.astype(np.float32))
    best[np.isneginf(best)] = empty
    return best


def bev_density(points: np.ndarray, extent: float = 40.0, resolution: float = 0.4, *,
                check_input: bool = True) -> np.ndarray:
    """Number of points in each BEV pixel, (size, size) float32 (BEVPlace++ uses +-40 m at 0.4 m)."""
    if check_input:
        points = as_cloud(points)
    cells, _, size = _bev_cells(points, extent, resolution)
    return np.bincount(cells, minlength=size * size).astype(np.float32).reshape(size, size)


def bev_max_height(
    points: np.ndarray,
    extent: float = 40.0,
    resolution: float = 0.4,
    height_offset: float = 0.0,
    empty: float = 0.0,
    *,
    check_input: bool = True,
) -> np.ndarray:
    """Highest ``z + height_offset`` in each BEV pixel, ``empty`` where no point falls.

    Pass a sensor's ``mounting_height`` as ``height_offset`` to get heights above the ground.
    """
    if check_input:
        points = as_cloud(points)
    cells, inside, size = _bev_cells(points, extent, resolution)
    heights = points[inside, 2] + np.float32(height_offset)
    return _max_per_cell(cells, heights, size * size, empty).reshape(size, size)


def _within_view(azimuth: np.ndarray, fov_deg: float) -> np.ndarray:
    if not 0 < fov_deg <= 360:
        raise ValueError(f"fov_deg must be in (0, 360] degrees of azimuth, got {fov_deg}")
    return np.abs(azimuth) <= np.radians(fov_deg) / 2


def in_view(points: np.ndarray, fov_deg: float) -> np.ndarray:
    """Which points lie within `fov_deg` degrees of azimuth centred on +x (all of them at 360)."""
    xy = np.asarray(points)[:, :2].astype(np.float64)
    return _within_view(np.arctan2(xy[:, 1], xy[:, 0]), fov_deg)


def polar_cells(points: np.ndarray, rings: int, sectors: int, max_range: float,
                fov_deg: float = 360.0) -> np.ndarray:
    """The polar cell (ring * sectors + sector) of each point, equal rings out to `max_range`; -1 at or beyond
    `max_range`. With 360 degrees the sectors go around from -pi; with less (a sensor that sees only ahead)
    they span the `fov_deg` degrees centred on +x, and a point outside that view (`in_view`) is -1 as well."""
    xy = np.asarray(points)[:, :2].astype(np.float64)
    radius = np.hypot(xy[:, 0], xy[:, 1])
    ring = np.floor(radius / max_range * rings).astype(np.int64)
    azimuth = np.arctan2(xy[:, 1], xy[:, 0])
    inside = _within_view(azimuth, fov_deg) & (radius < max_range)
    if fov_deg < 360:
        sector = np.clip(np.floor((azimuth / np.radians(fov_deg) + 0.5) * sectors).astype(np.int64), 0, sectors - 1)
    else:
        sector = np.floor((azimuth + np.pi) / (2 * np.pi) * sectors).astype(np.int64) % sectors
    return np.where(inside, ring * sectors + sector, -1)


def polar_image(
    points: np.ndarray,
    rings: int = 20,
    sectors: int = 60,
    max_range: float = 80.0,
    reduction: str = "max-height",
    height_offset: float = 0.0,
    fov_deg: float = 360.0,
    *,
    check_input: bool = True,
) -> np.ndarray:
    """Ring x sector image, (rings, sectors) float32 (defaults: ScanContext's 20 x 60 over 80 m).

    ``reduction`` is ``"max-height"`` (highest ``z + height_offset`` of a bin, 0 where empty, as in
    ScanContext) or ``"density"`` (number of points in the bin). ``fov_deg`` below 360 spreads the sectors
    over that field of view ahead (+x) instead of all around (`polar_cells`).
    """
    if check_input:
        points = as_cloud(points)
    if rings <= 0 or sectors <= 0 or not max_range > 0:
        raise ValueError(f"rings, sectors and max_range must be positive; got {rings}, {sectors}, {max_range}")
    if reduction not in ("max-height", "density"):
        raise ValueError(f"unknown reduction {reduction!r}; expected 'max-height' or 'density'")
    cells = polar_cells(points, rings, sectors, max_range, fov_deg)
    inside = cells >= 0
    cells = cells[inside]
    if reduction == "density":
        image = np.bincount(cells, minlength=rings * sectors).astype(np.float32)
    else:
        image = _max_per_cell(cells, points[inside, 2] + np.float32(height_offset), rings * sectors, 0.0)
    return image.reshape(rings, sectors)


_EDGE = 1e-6  # radians of rounding allowed at the edges of a field of view


def _sensor(sensor: SensorProfile | str) -> SensorProfile:
    return get_sensor(sensor) if isinstance(sensor, str) else sensor


def range_image_size(sensor: SensorProfile | str) -> tuple[int, int]:
    """Default (height, width) of a sensor's range image: one row per beam (or rows as fine as the horizontal
    resolution for a sensor without beams) and one column per firing over the horizontal field of view."""
    sensor = _sensor(sensor)
    down, up = sensor.vertical_fov
    height = sensor.beams or int(round((up - down) / sensor.horizontal_resolution))
    return height, sensor.columns


def _resolved_size(sensor: SensorProfile, height: int | None, width: int | None) -> tuple[int, int]:
    default_height, default_width = range_image_size(sensor)
    height, width = height or default_height, width or default_width
    if height <= 0 or width <= 0:
        raise ValueError(f"range image height and width must be positive; got {height} x {width}")
    return height, width


def range_image_pixels(
    points: np.ndarray,
    sensor: SensorProfile | str,
    height: int | None = None,
    width: int | None = None,
    *,
    check_input: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Row, column and range of every point inside the sensor's field of view, and the mask of those points."""
    if check_input:
        points = as_cloud(points)
    sensor = _sensor(sensor)
    height, width = _resolved_size(sensor, height, width)
    xyz = points[:, :3].astype(np.float64)
    ranges = np.linalg.norm(xyz, axis=1)
    pitch = np.arcsin(np.divide(xyz[:, 2], ranges, out=np.zeros_like(ranges), where=ranges > 0))
    yaw = np.arctan2(xyz[:, 1], xyz[:, 0])
    down, up = sensor.vertical_fov
    # the field of view is closed: a return on its edge (a beam at the bottom of the field) belongs to the
    # last row or column
    inside = (ranges > 0) & (pitch >= down - _EDGE) & (pitch <= up + _EDGE)
    inside &= np.abs(yaw) <= sensor.horizontal_fov / 2 + _EDGE
    row = np.floor((1.0 - (pitch - down) / (up - down)) * height).astype(np.int64).clip(0, height - 1)
    column = np.floor((0.5 - yaw / sensor.horizontal_fov) * width).astype(np.int64).clip(0, width - 1)
    return row[inside], column[inside], ranges[inside], inside


def range_image(
    points: np.ndarray,
    sensor: SensorProfile | str,
    height: int | None = None,
    width: int | None = None,
    *,
    check_input: bool = True,
) -> np.ndarray:
    """Spherical range image (2, height, width) float32: channel 0 range (m), channel 1 intensity.

    Size defaults to :func:`range_image_size`; each pixel keeps its nearest return; empty pixels are 0, and
    so is the intensity channel of a cloud without intensity.
    """
    if check_input:
        points = as_cloud(points)
    sensor = _sensor(sensor)
    height, width = _resolved_size(sensor, height, width)
    row, column, ranges, inside = range_image_pixels(points, sensor, height, width, check_input=False)
    cells = row * width + column
    # Pack (range, point number) into one int64 per point: the bits of a positive float32 order like the
    # float, so the minimum key of a pixel names its nearest point (ties go to the lower point number).
    keys = (ranges.astype(np.float32).view(np.int32).astype(np.int64) << 32) | np.arange(len(ranges))
    nearest = np.full(height * width, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(nearest, cells, keys)
    filled = nearest != np.iinfo(np.int64).max
    winners = nearest[filled] & 0xFFFFFFFF
    image = np.zeros((2, height * width), dtype=np.float32)
    image[0, filled] = ranges[winners]
    if points.shape[1] == 4:
        image[1, filled] = points[inside, 3][winners]
    return image.reshape(2, height, width)
