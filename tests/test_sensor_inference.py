import json

import numpy as np
import pytest

from lidarplace.scans.io import read_scan
from lidarplace.scans.sensor_inference import SensorInferenceError, infer_sensor, scan_mismatch
from lidarplace.scans.sensors import get_sensor
from lidarplace.scans.sequence import open_sequence, write_sequence
from lidarplace.scans.synthetic import simulate


@pytest.mark.parametrize("sensor", ["vlp16", "os1-64", "hdl32", "livox-avia"])
def test_simulated_scans_tell_their_sensor_without_world_json(sensor, tmp_path):
    simulate("urban", 3, 1, 3, sensor, tmp_path / "sim", progress=False)
    assert infer_sensor(open_sequence(tmp_path / "sim" / "00")) == sensor  # world.json names it
    (tmp_path / "sim" / "world.json").unlink()
    assert infer_sensor(open_sequence(tmp_path / "sim" / "00")) == sensor  # the scans alone


def test_real_scans_tell_their_sensor(real_data, tmp_path):
    assert infer_sensor(open_sequence(real_data / "hku_1")) == "livox-avia"
    kitti = [read_scan(path).points for path in sorted((real_data / "kitti00").glob("*.bin"))]
    write_sequence(tmp_path / "kitti", kitti, None, None)
    assert infer_sensor(open_sequence(tmp_path / "kitti")) == "hdl64"  # hdl32's field fits too; its rings do not
    nclt = read_scan(next((real_data / "nclt").glob("*.bin")))
    assert scan_mismatch(nclt.xyz, get_sensor("hdl32-inverted")) is None
    assert "elevation" in scan_mismatch(nclt.xyz, get_sensor("hdl32"))
    assert "azimuth" in scan_mismatch(kitti[0], get_sensor("livox-avia"))


def test_a_sequence_that_fits_no_profile_is_refused_with_what_to_do(tmp_path):
    cube = np.random.default_rng(0).uniform(-30, 30, (3000, 4)).astype(np.float32)
    write_sequence(tmp_path / "cube", [cube] * 3, None, None)
    with pytest.raises(SensorInferenceError, match="fit no sensor profile.*--sensor NAME"):
        infer_sensor(open_sequence(tmp_path / "cube"))
    (tmp_path / "world.json").write_text(json.dumps({"sensor": "vlp16"}))
    assert infer_sensor(open_sequence(tmp_path / "cube")) == "vlp16"
    with pytest.raises(SensorInferenceError, match="too few"):
        scan_mismatch(cube[:20], get_sensor("hdl64"))
