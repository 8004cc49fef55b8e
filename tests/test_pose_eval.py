import json

import numpy as np
import pytest

from lidarplace.evaluation.pose import PoseProtocol, evaluate_poses, write_pose_report
from lidarplace.localisation.verify import yaw_matrix


def _track(count: int) -> np.ndarray:
    poses = np.repeat(np.eye(4)[None], count, axis=0)
    poses[:, 0, 3] = np.arange(count) * 2.0
    return poses


def test_errors_are_the_hand_worked_ones():
    truth = _track(4)
    good = truth.copy()
    good[:, 1, 3] += [0.1, 0.2, 0.3, 0.4]  # position errors 0.1 .. 0.4 m
    turned = truth @ yaw_matrix(np.radians(2.0))  # 2 degrees everywhere, no position error
    missing = truth.copy()
    missing[1:] = np.nan
    result = evaluate_poses(truth, {"good": good, "turned": turned, "missing": missing})
    stats = result["methods"]["good"]["all"]
    assert stats["count"] == 4 and stats["position_mean_m"] == pytest.approx(0.25)
    assert stats["position_median_m"] == pytest.approx(0.25) and stats["orientation_median_deg"] == pytest.approx(0)
    assert result["methods"]["turned"]["all"]["orientation_mean_deg"] == pytest.approx(2.0)
    assert result["methods"]["missing"]["coverage"] == 0.25
    assert result["methods"]["missing"]["all"]["count"] == 1


def test_top1_right_restricts_the_statistics():
    truth = _track(3)
    estimate = truth.copy()
    estimate[2, 0, 3] += 5.0
    top1 = truth[:, :2, 3].copy()
    top1[2] += [10.0, 0.0]  # the third query retrieved a wrong place
    result = evaluate_poses(truth, {"apr": estimate}, top1, PoseProtocol(positive_radius=3.0))
    assert result["top1_right"] == 2
    assert result["methods"]["apr"]["all"]["position_mean_m"] == pytest.approx(5.0 / 3)
    assert result["methods"]["apr"]["top1_right"]["position_mean_m"] == pytest.approx(0.0)


def test_report_files(tmp_path):
    truth = _track(5)
    estimate = truth.copy()
    estimate[:, 1, 3] += 0.5
    result = evaluate_poses(truth, {"verified": estimate})
    paths = write_pose_report(tmp_path, result, truth, {"verified": estimate}, truth[:, :2, 3])
    report = json.loads(paths["pose_report.json"].read_text())
    assert report["methods"]["verified"]["all"]["position_median_m"] == pytest.approx(0.5)
    assert paths["pose_errors.png"].stat().st_size > 1000 and paths["trajectory.png"].stat().st_size > 1000


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        evaluate_poses(np.eye(4), {})
    with pytest.raises(ValueError, match="apr: expected poses of shape"):
        evaluate_poses(_track(3), {"apr": _track(2)})
    with pytest.raises(ValueError, match="top-1 positions"):
        evaluate_poses(_track(3), {}, np.zeros((3, 3)))
