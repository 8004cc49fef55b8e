import json

import numpy as np
import pytest
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.scans.sensors import SENSORS
from lidarplace.scans.sequence import open_sequence

runner = CliRunner()


def info(*args):
    result = runner.invoke(app, ["scan", "info", *map(str, args)])
    return result, (json.loads(result.stdout) if result.exit_code == 0 else None)


@pytest.mark.parametrize(
    ("path", "points", "format"),
    [("kitti00/000094.bin", 121618, "kitti"), ("nclt/1326652795280148.bin", 23546, "nclt"),
     ("hku_1/Scans/000000.pcd", 3430, "pcd")],
)
def test_scan_info_on_real_scans(real_data, path, points, format):
    result, report = info(real_data / path)
    assert result.exit_code == 0, result.output
    assert report["points"] == points and report["format"] == format
    assert report["fields"][:3] == ["x", "y", "z"] and "intensity" in report["fields"]
    low, high = report["bounds"]["min"], report["bounds"]["max"]
    assert len(low) == 3 and all(a < b for a, b in zip(low, high, strict=True))


def test_scan_info_on_sequence_folder(real_data):
    result, report = info(real_data / "hku_1")
    assert result.exit_code == 0, result.output
    assert report["frames"] == 314 and report["has_poses"] and report["has_times"]
    assert report["points"] == 3430 and "intensity" in report["fields"]


def test_corrupt_scan_gives_one_line_error(real_data, tmp_path):
    data = (real_data / "kitti00" / "000094.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:100001])
    result = runner.invoke(app, ["scan", "info", str(tmp_path / "cut.bin")])
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "cut.bin" in lines[0] and "100001 bytes" in lines[0]
    assert "Traceback" not in result.output


@pytest.mark.parametrize("sensor", sorted(SENSORS))
def test_scan_info_with_each_sensor_profile(real_data, sensor):
    result, report = info(real_data / "kitti00" / "000094.bin", "--sensor", sensor)
    assert result.exit_code == 0, result.output
    assert report["sensor"]["name"] == sensor and 0 <= report["sensor"]["fraction_inside_profile"] <= 1


def test_each_real_scan_fits_its_own_sensor(real_data):
    for path, sensor in [("kitti00/000094.bin", "hdl64"), ("nclt/1326652795280148.bin", "hdl32-inverted"),
                         ("hku_1/Scans/000000.pcd", "livox-avia")]:
        _, report = info(real_data / path, "--sensor", sensor)
        assert report["sensor"]["fraction_inside_profile"] > 0.95, (path, report["sensor"])
    _, report = info(real_data / "hku_1/Scans/000000.pcd", "--sensor", "vlp16")
    assert report["sensor"]["fraction_inside_profile"] < 0.9  # +-15 degrees cannot hold a +-38 degree Avia scan


def test_unknown_sensor_and_missing_path(tmp_path, real_data):
    result = runner.invoke(app, ["scan", "info", str(real_data / "kitti00" / "000094.bin"), "--sensor", "hdl99"])
    assert result.exit_code == 2 and "unknown sensor profile 'hdl99'" in result.output
    result = runner.invoke(app, ["scan", "info", str(tmp_path / "none.bin")])
    assert result.exit_code == 2 and "no such file" in result.output


def test_scan_slice_copies_a_time_window_with_poses_and_times(real_data, tmp_path):
    out = tmp_path / "before"
    result = runner.invoke(app, ["scan", "slice", str(real_data / "hku_1"), "--out", str(out), "--from", "8",
                                 "--until", "9.4"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    source, sliced = open_sequence(real_data / "hku_1"), open_sequence(out)
    elapsed = source.times - source.times[0]
    keep = np.flatnonzero((elapsed >= 8) & (elapsed < 9.4))
    assert report["frames"] == len(sliced) == len(keep) > 0 and report["first_frame"] == keep[0]
    np.testing.assert_array_equal(sliced.poses, source.poses[keep])
    np.testing.assert_array_equal(sliced.times, source.times[keep])
    np.testing.assert_array_equal(sliced.read(0).xyz, source.read(int(keep[0])).xyz)
    assert not out.with_name("before.partial").exists()


def test_scan_slice_refuses_an_empty_window_and_an_existing_folder(real_data, tmp_path):
    empty = runner.invoke(app, ["scan", "slice", str(real_data / "hku_1"), "--out", str(tmp_path / "x"),
                                "--from", "500"])
    assert empty.exit_code == 2 and "no frame between 500 s" in empty.output and "lasts 123.9 s" in empty.output
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()
    (tmp_path / "y").mkdir()
    taken = runner.invoke(app, ["scan", "slice", str(real_data / "hku_1"), "--out", str(tmp_path / "y")])
    assert taken.exit_code == 2 and "exists already" in taken.output
    no_times = runner.invoke(app, ["scan", "slice", str(real_data / "kitti08_pair"), "--out", str(tmp_path / "z")])
    assert no_times.exit_code == 2 and "error:" in no_times.output
