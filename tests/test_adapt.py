"""What `lidarplace adapt` refuses, checked on the real hku_1 run (the whole fine-tuning runs in
test_service_server.py's adapt job)."""

import numpy as np
import pytest
from conftest import DATA

from lidarplace.scans.poses import write_kitti_poses
from lidarplace.scans.sequence import open_sequence, slice_sequence
from lidarplace.training.adapt import AdaptConfig, AdaptError, adapt, cut_drive, pose_drift, scene_radii

HKU = DATA / "hku_1"


def hku_with_poses(folder, poses):
    """hku_1's scans and times with other poses (its FAST-LIO layout)."""
    folder.mkdir()
    (folder / "Scans").symlink_to(HKU / "Scans")
    (folder / "times.txt").write_text((HKU / "times.txt").read_text())
    write_kitti_poses(folder / "optimized_poses.txt", poses)
    return open_sequence(folder)


def test_the_check_part_is_the_latest_revisits_at_the_first_spacing_that_has_enough():
    drive = cut_drive(open_sequence(HKU), AdaptConfig())
    assert drive.exclusion_s == 30.0 and drive.check_revisits == 16 and drive.train_revisits == 24
    assert 105.0 < drive.cut_s < 124.0  # hku_1's 40 revisits lie between 105 and 124 s
    short = cut_drive(open_sequence(HKU), AdaptConfig(min_check_revisits=40))  # 40 at 30 s leave none to train
    assert short.exclusion_s == 20.0 and short.check_revisits == 40 and short.train_revisits == 20


def test_a_drive_without_enough_revisits_is_refused_with_the_counts(tmp_path):
    slice_sequence(open_sequence(HKU), tmp_path / "start", until=40.0)  # a walk that has not come back yet
    with pytest.raises(AdaptError, match=r"too few revisit queries .*: 0 at 30 s, 0 at 20 s; adapt needs at least "
                                         "9: 8 to check"):
        cut_drive(open_sequence(tmp_path / "start"), AdaptConfig(time_exclusions=(30.0, 20.0)))
    assert cut_drive(open_sequence(tmp_path / "start"), AdaptConfig()).exclusion_s == 15.0  # 9 revisits 15 s apart
    with pytest.raises(AdaptError, match="too few revisit queries"):  # refused before any training
        adapt([HKU], tmp_path / "out", AdaptConfig(min_check_revisits=400))
    assert not (tmp_path / "out" / "adapted").exists()


def test_poses_that_drift_where_the_drive_revisits_are_refused(tmp_path):
    sequence = open_sequence(HKU)
    kept = pose_drift(cut_drive(sequence, AdaptConfig()), AdaptConfig(), 21.0)  # loop-closed SLAM poses
    assert kept["registered"] >= 5 and kept["median_m"] < 1.0
    drifting = sequence.poses.copy()
    drifting[:, 0, 3] += 0.04 * (sequence.times - sequence.times[0])  # 4 cm a second, as odometry may drift
    with pytest.raises(AdaptError, match="the poses drift"):
        adapt([hku_with_poses(tmp_path / "drift", drifting).path], tmp_path / "out", AdaptConfig())


def test_the_radii_follow_the_scene():
    room = scene_radii(np.array([[0.0, 0.0, 0.0], [15.0, 12.0, 0.0]]))
    city = scene_radii(np.array([[0.0, 0.0, 0.0], [400.0, 300.0, 0.0]]))
    assert room["negative_radius"] == 5.0 and room["coarse_weight"] == 0.0
    assert city["negative_radius"] == 20.0 and city["coarse_weight"] == 1.0
