import csv
import json

import numpy as np
import pytest

from lidarplace.evaluation.pose import PoseProtocol, evaluate_poses, reliability, write_pose_report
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


def test_share_right_counts_missing_poses_and_the_reliability_table_shows_confident_wrong_ones(tmp_path):
    truth = _track(5)
    # "sure": confident everywhere, right on queries 0-1, 3 m off on 2, turned 6 deg on 3, no pose for 4
    sure = truth.copy()
    sure[2, 1, 3] += 3.0
    sure[3] = sure[3] @ yaw_matrix(np.radians(6.0))
    sure[4] = np.nan
    # "modest": right everywhere, within 2 m (1.9) and 5 deg (4.9), with low and middling confidences
    modest = truth.copy()
    modest[:, 1, 3] += 1.9
    modest = modest @ yaw_matrix(np.radians(4.9))
    confidences = {"sure": np.array([0.95, 1.0, 0.92, 0.99, 0.97]), "modest": np.array([0.05, 0.35, 0.3, 0.6, 0.0])}
    result = evaluate_poses(truth, {"sure": sure, "modest": modest}, confidences=confidences)
    sure_result, modest_result = result["methods"]["sure"], result["methods"]["modest"]
    assert sure_result["right"] == pytest.approx(2 / 5) and modest_result["right"] == 1.0
    top = sure_result["reliability"][-1]
    assert (top["low"], top["high"], top["count"], top["right"]) == (0.9, 1.0, 4, 0.5)  # 1.0 falls in the last bin
    assert sum(row["count"] for row in sure_result["reliability"]) == 4  # the missing pose is in no bin
    assert sure_result["confident"] == {"share": 0.8, "right": 0.5}
    counts = [row["count"] for row in modest_result["reliability"]]
    assert counts == [2, 0, 0, 2, 0, 0, 1, 0, 0, 0] and modest_result["reliability"][3]["right"] == 1.0
    assert modest_result["reliability"][1]["right"] is None and modest_result["confident"] == {"share": 0.0,
                                                                                               "right": None}
    assert sure_result["all"]["position_p90_m"] == pytest.approx(np.percentile([0, 0, 3, 0], 90))

    paths = write_pose_report(tmp_path, result, truth, {"sure": sure, "modest": modest}, frames=[10, 11, 12, 13, 14])
    rows = list(csv.DictReader(paths["pose_answers.csv"].open()))
    assert len(rows) == 10 and [row["frame"] for row in rows[:5]] == ["10", "11", "12", "13", "14"]
    assert rows[2] == {"frame": "12", "method": "sure", "position_error_m": "3", "orientation_error_deg": "0",
                       "confidence": "0.92", "right": "0"}
    assert rows[3]["orientation_error_deg"].startswith("6") and rows[3]["right"] == "0"
    assert rows[4] == {"frame": "14", "method": "sure", "position_error_m": "", "orientation_error_deg": "",
                       "confidence": "", "right": "0"}
    assert rows[5]["method"] == "modest" and rows[5]["right"] == "1" and rows[5]["confidence"] == "0.05"
    report = json.loads(paths["pose_report.json"].read_text())
    sure_report = report["methods"]["sure"]
    assert sure_report["reliability"][-1]["right"] == 0.5 and "confidences" not in sure_report
    assert paths["reliability.png"].stat().st_size > 1000


def test_reliability_bins_are_half_open_but_the_last():
    table = reliability(np.array([0.0, 0.1, 0.1999, 0.2, 1.0, np.nan]), np.array([1, 0, 1, 1, 0, 1], bool), bins=5)
    assert [row["count"] for row in table] == [3, 1, 0, 0, 1]
    assert table[0]["right"] == pytest.approx(2 / 3) and table[4]["right"] == 0.0


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        evaluate_poses(np.eye(4), {})
    with pytest.raises(ValueError, match="apr: expected poses of shape"):
        evaluate_poses(_track(3), {"apr": _track(2)})
    with pytest.raises(ValueError, match="top-1 positions"):
        evaluate_poses(_track(3), {}, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="apr: expected 3 confidences"):
        evaluate_poses(_track(3), {"apr": _track(3)}, confidences={"apr": np.zeros(2)})
