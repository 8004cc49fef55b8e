"""Ground truth from poses: the published counts on the real fixtures, boundaries, files and bad input."""


import numpy as np
import pytest
from conftest import DATA

from lidarplace.evaluation.groundtruth import (
    GroundTruthError,
    across_sessions_truth,
    groundtruth_filename,
    load_groundtruth,
    save_groundtruth,
    within_sequence_truth,
)
from lidarplace.evaluation.protocols import ProtocolError, get_protocol
from lidarplace.scans.poses import read_kitti_poses, read_times

KITTI_FRAME_PERIOD = 0.10363


def test_kitti00_revisits_under_logg3d():
    # Camera poses as in poses_00.csv (LoGG3D-Net measures between them too), times evenly spaced.
    poses = read_kitti_poses(DATA / "kitti00" / "poses_00.csv")
    times = np.arange(len(poses)) * KITTI_FRAME_PERIOD
    truth = within_sequence_truth(poses, times, get_protocol("kitti-logg3d"))
    assert len(poses) == 4541
    assert truth.is_query.sum() == 4251
    assert (truth.is_query & truth.has_positive).sum() == 774
    assert not truth.has_positive[~truth.is_query].any()


def test_hku1_revisits():
    poses = read_kitti_poses(DATA / "hku_1" / "optimized_poses.txt")
    times = read_times(DATA / "hku_1" / "times.txt")
    truth = within_sequence_truth(poses, times, get_protocol("kitti-logg3d"))
    assert truth.has_positive.sum() == 40


def test_time_exclusion_boundary_and_positive_sets():
    times = np.array([0, 10, 29.5, 30, 39.9, 40])
    positions = np.array([[0, 0, 0], [3, 0, 0], [0.5, 0, 0], [3, 0, 0], [3, 0, 0], [3.5, 0, 0]], float)
    truth = within_sequence_truth(positions, times, get_protocol("kitti-logg3d"))
    # a database frame is at least 30 s older: t_q = 30 sees t = 0; t_q = 40 also sees t = 10.
    assert truth.database_size.tolist() == [0, 0, 0, 1, 1, 2]
    assert truth.is_query.tolist() == [False, False, False, True, True, True]
    # frame 3 is exactly 3 m from frame 0 (<= 3 m counts); frame 5 is 3.5 m from 0 but 0.5 m from 1.
    assert [truth.positives[i].tolist() for i in range(6)] == [[], [], [], [0], [0], [1]]


def test_across_sessions_positive_sets():
    db = np.array([[0.0, 0], [20, 0], [25, 0], [26, 0]])
    queries = np.array([[0.0, 0], [100, 0]])
    truth = across_sessions_truth(queries, db, get_protocol("pnv"))
    assert truth.positives[0].tolist() == [0, 1, 2]  # 25 m is within 25 m, 26 m is not
    assert truth.has_positive.tolist() == [True, False]
    strict = across_sessions_truth(queries, db, get_protocol("pnv", {"strict_radius": True}))
    assert strict.positives[0].tolist() == [0, 1]


def two_laps(radius):
    """Two laps of a circle, 24 frames a lap, a frame every 2 s: under kitti-logg3d frames 15..47 are queries."""
    angles = np.linspace(0, 4 * np.pi, 48, endpoint=False)
    return np.column_stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(48)]), 2.0 * np.arange(48)


def warned(truth):
    return [(w["kind"], w["field"], w["num_affected"], w["num_queries"], w["degenerate"]) for w in truth.warnings]


def test_ignore_band_over_a_small_scene_is_degenerate():
    positions, times = two_laps(6.0)  # 12 m across: inside kitti-logg3d's 20 m band
    truth = within_sequence_truth(positions, times, get_protocol("kitti-logg3d"))
    assert warned(truth) == [("no-false-positive", "ignore_radius", 33, 33, True)]
    assert truth.warnings[0]["message"] == (
        "kitti-logg3d: every database frame of all 33 queries lies within the 20 m ignore band (or is a "
        "positive): no match can count as a false positive, so precision and max-F1 mean nothing; use --set "
        "ignore_radius=none or a smaller ignore_radius")
    assert within_sequence_truth(positions, times, get_protocol("kitti-logg3d", {"ignore_radius": "none"})).warnings \
        == []
    # 40 m across: the frames opposite a query lie beyond the band.
    assert within_sequence_truth(*two_laps(20.0), get_protocol("kitti-logg3d")).warnings == []


def test_band_check_counts_only_the_frames_a_query_may_retrieve():
    # Frame 3 (t 45) may retrieve frames 0 and 1, 5 m away, inside the band; frame 2, 95 m away, is too recent.
    # Frame 2 (t 40) retrieves the same two frames from 100 m. So half the queries: the warning's threshold.
    positions = np.array([[0, 0, 0], [10, 0, 0], [100, 0, 0], [5, 0, 0]], float)
    truth = within_sequence_truth(positions, np.array([0.0, 10, 40, 45]), get_protocol("kitti-logg3d"))
    assert warned(truth) == [("no-false-positive", "ignore_radius", 1, 2, False)]
    assert "1 of 2 queries (50.0%)" in truth.warnings[0]["message"]


def test_positive_radius_over_the_scene_leaves_no_negative():
    positions, times = two_laps(6.0)
    for band in ("none", 30):  # a band that adds nothing to the positive radius gets no warning of its own
        protocol = get_protocol("kitti-logg3d", {"positive_radius": 12.5, "ignore_radius": band})
        truth = within_sequence_truth(positions, times, protocol)
        assert warned(truth) == [("no-negative", "positive_radius", 33, 33, True)]
        assert "use a smaller positive_radius" in truth.warnings[0]["message"]


def test_across_sessions_warns_from_half_the_queries_with_the_share():
    db = np.array([[0.0, 0], [10, 0]])
    covered, far = [5.0, 0], [100.0, 0]
    truth = across_sessions_truth(np.array([covered, covered, covered, far]), db, get_protocol("pnv"))
    assert warned(truth) == [("no-negative", "positive_radius", 3, 4, False)]
    assert truth.warnings[0]["share"] == 0.75
    assert "every database frame of 3 of 4 queries (75.0%) lies within the 25 m positive radius" \
        in truth.warnings[0]["message"]
    assert across_sessions_truth(np.array([covered, far, far]), db, get_protocol("pnv")).warnings == []


def test_queries_from_keeps_earlier_frames_in_the_database_only():
    times = np.array([0, 10, 30, 40, 50])
    positions = np.array([[0, 0, 0], [3, 0, 0], [0.5, 0, 0], [3, 0, 0], [9, 0, 0]], float)
    truth = within_sequence_truth(positions, times, get_protocol("kitti-logg3d", {"queries_from": 40}))
    assert truth.is_query.tolist() == [False, False, False, True, True]
    assert truth.database_size.tolist() == [0, 0, 1, 2, 2]  # frames before 40 s are still retrieved
    assert [truth.positives[i].tolist() for i in (3, 4)] == [[0, 1], []]
    assert groundtruth_filename(get_protocol("kitti-logg3d", {"queries_from": 40})) == "is_revisit_D-3_T-30_from-40.npz"
    with pytest.raises(ProtocolError, match="queries_from"):
        get_protocol("pnv", {"queries_from": 10})


def test_hku1_split_after_70_s_holds_its_revisits_and_near_misses():
    poses = read_kitti_poses(DATA / "hku_1" / "optimized_poses.txt")
    times = read_times(DATA / "hku_1" / "times.txt")
    truth = within_sequence_truth(poses, times, get_protocol("kitti-logg3d", {"ignore_radius": None,
                                                                              "queries_from": 70}))
    assert truth.is_query.sum() == 124 and truth.has_positive.sum() == 40
    assert np.flatnonzero(truth.is_query)[0] == 190
    assert truth.warnings == []  # without the band, a wrong match can count


def test_file_named_by_parameters_round_trips(tmp_path):
    protocol = get_protocol("kitti-logg3d")
    truth = within_sequence_truth(np.zeros((3, 3)), np.array([0.0, 31, 62]), protocol)
    path = save_groundtruth(tmp_path, truth, protocol)
    assert path.name == "is_revisit_D-3_T-30.npz"
    loaded, values = load_groundtruth(path)
    assert values == protocol.model_dump()
    assert loaded.has_positive.tolist() == [False, True, True]
    assert loaded.positives[2].tolist() == [0, 1]
    assert loaded.warnings == truth.warnings and truth.warnings[0]["kind"] == "no-negative"  # one place only
    assert groundtruth_filename(get_protocol("pnv")) == "positives_D-25_2D.npz"
    assert groundtruth_filename(get_protocol("wildplaces-intra")) == "is_revisit_D-3_T-600_2D_strict.npz"
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(GroundTruthError, match="not a ground-truth file"):
        load_groundtruth(tmp_path / "junk.npz")


def test_bad_poses_and_times():
    protocol = get_protocol("kitti-logg3d")
    with pytest.raises(GroundTruthError, match=r"expected one time per frame \(3,\)"):
        within_sequence_truth(np.zeros((3, 3)), np.zeros(4), protocol)
    with pytest.raises(GroundTruthError, match="times go backwards at frame 2"):
        within_sequence_truth(np.zeros((3, 3)), np.array([0.0, 5, 1]), protocol)
    with pytest.raises(GroundTruthError, match="NaN"):
        within_sequence_truth(np.full((3, 3), np.nan), np.arange(3.0), protocol)
    with pytest.raises(GroundTruthError, match=r"expected \(F, 4, 4\) poses"):
        within_sequence_truth(np.zeros((3, 5)), np.arange(3.0), protocol)
    with pytest.raises(GroundTruthError, match="3-D distances but positions are 2-D"):
        within_sequence_truth(np.zeros((3, 2)), np.arange(3.0), protocol)
    with pytest.raises(GroundTruthError, match="expected an across-sessions one"):
        across_sessions_truth(np.zeros((1, 2)), np.zeros((1, 2)), protocol)
