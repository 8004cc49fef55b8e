import numpy as np
import pytest
from conftest import rotate_yaw

from lidarplace.scans.preprocess import CloudError
from lidarplace.scans.projections import (
    bev_density,
    bev_max_height,
    polar_image,
    range_image,
    range_image_pixels,
    range_image_size,
)
from lidarplace.scans.sensors import UnknownSensorError, get_sensor


def cloud(*rows):
    return np.array(rows, dtype=np.float32)


def spherical(range_, yaw, pitch, intensity=0.0):
    return [range_ * np.cos(pitch) * np.cos(yaw), range_ * np.cos(pitch) * np.sin(yaw), range_ * np.sin(pitch),
            intensity]


# --- BEV --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "x, y, row, column",
    [
        (10.1, -5.3, 74, 113),  # floor((10.1 + 40) / 0.4) = 125 -> row 199 - 125; floor(34.7 / 0.4) = 86
        (0.1, 0.1, 99, 99),
        (-0.1, -0.1, 100, 100),
        (39.9, 39.9, 0, 0),  # far forward and left: top-left corner
        (-40.0, -40.0, 199, 199),
        (39.9, -39.9, 0, 199),  # far forward and right: top-right corner
    ],
)
def test_a_point_lands_in_its_bev_pixel(x, y, row, column):
    image = bev_density(cloud([x, y, 1.0]))
    assert image.shape == (200, 200) and image.dtype == np.float32
    assert image[row, column] == 1 and image.sum() == 1


def test_points_outside_the_bev_square_are_dropped():
    assert bev_density(cloud([40.0, 0, 0], [0, 40.0, 0], [-40.01, 0, 0])).sum() == 0


def test_bev_density_counts_and_max_height_takes_the_highest():
    points = cloud([1.0, 1.0, -1.0], [1.1, 1.1, 2.5], [1.2, 1.05, 0.5], [-3.0, 2.0, -1.5])
    density = bev_density(points, extent=4.0, resolution=1.0)
    assert density.shape == (8, 8)
    assert density[2, 2] == 3 and density[6, 1] == 1 and density.sum() == 4
    height = bev_max_height(points, extent=4.0, resolution=1.0, height_offset=1.5, empty=-9.0)
    assert height[2, 2] == pytest.approx(4.0) and height[6, 1] == pytest.approx(0.0)
    assert (height == -9.0).sum() == 62


def test_bev_size_must_be_a_whole_number_of_pixels():
    with pytest.raises(ValueError, match="whole number"):
        bev_density(cloud([0, 0, 0]), extent=40.0, resolution=0.3)
    with pytest.raises(ValueError, match="positive"):
        bev_density(cloud([0, 0, 0]), extent=40.0, resolution=0.0)


# --- polar ------------------------------------------------------------------------------------------------


def test_a_point_lands_in_its_ring_and_sector():
    image = polar_image(cloud(spherical(10.5, 0.01, 0.0)), reduction="density")
    # ring floor(10.5 / 80 * 20) = 2; azimuth just above 0 is sector floor(pi / (2 pi) * 60) = 30
    assert image.shape == (20, 60) and image[2, 30] == 1 and image.sum() == 1
    behind_left = polar_image(cloud(spherical(79.0, np.pi - 0.01, 0.0)), reduction="density")
    assert behind_left[19, 59] == 1
    assert polar_image(cloud(spherical(80.0, 0.0, 0.0)), reduction="density").sum() == 0


@pytest.mark.parametrize("reduction", ["max-height", "density"])
@pytest.mark.parametrize("shift", [1, 7, -13, 59])
def test_a_yaw_of_k_sectors_rolls_the_polar_image_by_k_columns(reduction, shift):
    rng = np.random.default_rng(abs(shift))
    sectors = 60
    width = 2 * np.pi / sectors
    # keep every azimuth clear of the sector borders, so that rounding cannot move a point across one
    azimuth = -np.pi + (rng.integers(0, sectors, 3000) + rng.uniform(0.1, 0.9, 3000)) * width
    radius = rng.uniform(1, 79, 3000)
    points = np.column_stack([radius * np.cos(azimuth), radius * np.sin(azimuth), rng.uniform(-2, 5, 3000)])
    points = points.astype(np.float32)
    image = polar_image(points, sectors=sectors, reduction=reduction, height_offset=2.0)
    rotated = polar_image(rotate_yaw(points, shift * width), sectors=sectors, reduction=reduction,
                          height_offset=2.0)
    assert image.any()
    np.testing.assert_array_equal(rotated, np.roll(image, shift, axis=1))


def test_polar_max_height_adds_the_offset_and_leaves_empty_bins_at_zero():
    image = polar_image(cloud(spherical(10.5, 0.01, 0.0)), height_offset=1.73)
    assert image[2, 30] == pytest.approx(1.73) and np.count_nonzero(image) == 1


def test_polar_sectors_across_a_field_of_view_ahead():
    fov = 70.0  # 60 sectors of 70/60 degrees from -35 (right) to +35 (left)
    points = cloud(spherical(10.5, 0.0, 0.0), spherical(10.5, np.radians(34.9), 0.0),
                   spherical(10.5, np.radians(-34.9), 0.0), spherical(10.5, np.radians(35.5), 0.0),
                   spherical(10.5, np.pi, 0.0))
    image = polar_image(points, reduction="density", fov_deg=fov)
    assert image[2, 30] == 1 and image[2, 59] == 1 and image[2, 0] == 1 and image.sum() == 3


def test_polar_options_are_checked():
    with pytest.raises(ValueError, match="unknown reduction 'mean'"):
        polar_image(cloud([1, 0, 0]), reduction="mean")
    with pytest.raises(ValueError, match="positive"):
        polar_image(cloud([1, 0, 0]), rings=0)
    with pytest.raises(ValueError, match=r"fov_deg must be in \(0, 360\]"):
        polar_image(cloud([1, 0, 0]), fov_deg=0)


# --- range image ------------------------------------------------------------------------------------------


def row_centre_pitch(sensor, row, height):
    down, up = sensor.vertical_fov
    return down + (1 - (row + 0.5) / height) * (up - down)


@pytest.mark.parametrize("yaw, column", [(0.0, 1000), (np.pi / 2, 500), (-np.pi / 2, 1500), (np.pi - 1e-3, 0)])
def test_a_point_lands_in_its_range_image_pixel(yaw, column):
    hdl64 = get_sensor("hdl64")
    pitch = row_centre_pitch(hdl64, 10, 64)
    image = range_image(cloud(spherical(20.0, yaw, pitch, intensity=0.25)), "hdl64")
    assert image.shape == (2, 64, 2000) and image.dtype == np.float32
    assert image[0, 10, column] == pytest.approx(20.0) and image[1, 10, column] == pytest.approx(0.25)
    assert np.count_nonzero(image[0]) == 1


def test_rows_follow_eq_3_from_the_top_of_the_field_of_view():
    hdl64 = get_sensor("hdl64")
    down, up = hdl64.vertical_fov
    points = cloud(spherical(10.0, 0.0, up - 1e-4), spherical(10.0, 0.0, down + 1e-4),
                   spherical(10.0, 0.0, up + 0.01), spherical(10.0, 0.0, down - 0.01))
    rows, columns, _, inside = range_image_pixels(points, hdl64)
    np.testing.assert_array_equal(rows, [0, 63])
    np.testing.assert_array_equal(inside, [True, True, False, False])


@pytest.mark.parametrize("order", [[0, 1, 2], [2, 1, 0], [1, 2, 0]])
def test_the_nearest_return_of_a_pixel_is_kept(order):
    pitch = row_centre_pitch(get_sensor("hdl64"), 30, 64)
    points = cloud(spherical(20.0, 0.0, pitch, 0.1), spherical(7.0, 0.0, pitch, 0.7), spherical(12.0, 0.0, pitch, 0.3))
    image = range_image(points[order], "hdl64")
    assert image[0, 30, 1000] == pytest.approx(7.0) and image[1, 30, 1000] == pytest.approx(0.7)
    assert np.count_nonzero(image[0]) == 1


def test_a_narrow_field_of_view_spans_the_image_width():
    avia = get_sensor("livox-avia")
    height, width = range_image_size(avia)
    assert (height, width) == (276, 251)
    half = avia.horizontal_fov / 2
    points = cloud(spherical(5.0, 0.0, 0.0, 1.0), spherical(5.0, half - 1e-3, 0.0), spherical(5.0, -half + 1e-3, 0.0),
                   spherical(5.0, half + 0.01, 0.0), spherical(5.0, 0.0, avia.vertical_fov[1] + 0.01))
    rows, columns, _, inside = range_image_pixels(points, avia)
    np.testing.assert_array_equal(columns, [125, 0, 250])
    np.testing.assert_array_equal(rows, [138, 138, 138])
    np.testing.assert_array_equal(inside, [True, True, True, False, False])


def test_range_image_size_can_be_chosen_and_xyz_clouds_have_zero_intensity():
    image = range_image(cloud([10.0, 0.0, 0.0]), get_sensor("hdl64"), height=32, width=900)
    assert image.shape == (2, 32, 900) and image[0].max() == pytest.approx(10.0) and not image[1].any()
    with pytest.raises(ValueError, match="positive"):
        range_image(cloud([10.0, 0.0, 0.0]), "hdl64", height=-1)


def test_a_point_at_the_sensor_origin_is_dropped():
    assert np.count_nonzero(range_image(cloud([0, 0, 0], [5, 0, 0]), "vlp16")[0]) == 1


def test_unknown_sensor_names_the_known_ones():
    with pytest.raises(UnknownSensorError, match="hdl64"):
        range_image(cloud([1, 0, 0]), "hdl-128")


# --- bad input --------------------------------------------------------------------------------------------

PROJECTIONS = [bev_density, bev_max_height, polar_image, lambda p: range_image(p, "hdl64")]
BAD_CLOUDS = [
    (np.zeros((0, 3), np.float32), "empty"),
    (cloud([1, 2, np.nan]), "NaN"),
    (np.zeros((4, 5), np.float32), "shape"),
    (np.zeros((4, 3), np.uint16), "dtype"),
]


@pytest.mark.parametrize("project", PROJECTIONS)
@pytest.mark.parametrize("bad, message", BAD_CLOUDS)
def test_projections_refuse_bad_clouds(project, bad, message):
    with pytest.raises(CloudError, match=message):
        project(bad)
