"""Calibration and loop closures on a small simulated world with exact poses (shared, built once)."""

import csv
import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from conftest import TINY_SCR
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.evaluation.loops import find_loop_closures, g2o_information, read_g2o_edges
from lidarplace.index.build import build_database
from lidarplace.index.database import Match
from lidarplace.localisation.calibrate import (
    CalibrationError,
    Tolerance,
    calibrate_database,
    fit_calibration,
)
from lidarplace.localisation.locate import Localiser, database_encoder, nearest_first
from lidarplace.localisation.place_scans import keep_place_scans
from lidarplace.localisation.verify import Calibration
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.poses import pose_errors, write_kitti_poses, write_times
from lidarplace.scans.sequence import open_sequence, write_sequence
from lidarplace.scans.synthetic import simulate

runner = CliRunner()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("world")
    simulate("urban", 1, 2, 40, "hdl32", root / "sim", progress=False)
    build_database(root / "sim" / "00", root / "db", ScanContext())
    keep_place_scans(root / "db", root / "sim" / "00")
    calibration = calibrate_database(root / "db", root / "sim" / "01", every=3)
    first, second = open_sequence(root / "sim" / "00"), open_sequence(root / "sim" / "01")
    # one sequence that drives session 00 and, a minute later, session 01: loops within it are revisits
    times = np.concatenate([first.times, second.times + first.times[-1] + 60.0])
    write_sequence(root / "merged", (scan.points for scans in (first, second) for scan in scans),
                   np.concatenate([first.poses, second.poses]), times)
    return root, calibration


def test_calibration_reaches_the_precision_it_reports(world):
    root, calibration = world
    assert calibration.calibrated and calibration.target_precision == 0.99
    report = calibration.report
    assert report["verification_precision"] >= 0.99 and report["verification_recall"] > 0.5
    assert 0 < report["right_candidates"] < report["candidates"]  # hard negatives were registered
    assert Calibration.load(root / "db") == calibration


def test_loop_closures_load_back_from_g2o_and_are_true(world, tmp_path):
    root, _ = world
    sequence = open_sequence(root / "merged")
    result = runner.invoke(app, ["loops", "--sequence", str(root / "merged"), "--out", str(tmp_path / "loops.g2o"),
                                 "--calibration", str(root / "db"), "--verify-top", "1"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.splitlines()[-1])["closures"] >= 20
    edges = read_g2o_edges(tmp_path / "loops.g2o")
    with open(tmp_path / "loops.csv") as table:
        rows = list(csv.DictReader(table))
    assert len(edges) == len(rows) >= 20
    for (source, target, transform, information), row in zip(edges, rows, strict=True):
        assert (source, target) == (int(row["from_frame"]), int(row["to_frame"]))
        assert sequence.times[target] - sequence.times[source] >= 30.0
        assert np.allclose(transform[:3, 3], [float(row[k]) for k in "xyz"], atol=1e-5)
        assert np.degrees(np.arctan2(transform[1, 0], transform[0, 0])) == pytest.approx(float(row["yaw_deg"]),
                                                                                          abs=1e-3)
        truth = np.linalg.inv(sequence.poses[source]) @ sequence.poses[target]
        position, rotation = pose_errors(transform[None], truth[None])
        assert position[0] <= Tolerance().max_position_error and rotation[0] <= Tolerance().max_rotation_error
        assert np.allclose(information, information.T) and np.all(np.linalg.eigvalsh(information) > 0)


def test_g2o_information_reorders_rotation_after_translation():
    information = np.diag([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])  # open3d: rotation then translation
    assert np.allclose(np.diag(g2o_information(information)), [10.0, 20.0, 30.0, 4.0, 8.0, 12.0])


def test_loops_and_calibration_refuse_bad_input(world, tmp_path):
    root, calibration = world
    with pytest.raises(ValueError, match="calibrated"):
        find_loop_closures(open_sequence(root / "sim" / "00"), ScanContext(), Calibration(),
                           open_sequence(root / "sim" / "00").times)
    result = runner.invoke(app, ["loops", "--sequence", str(root / "merged"), "--out", str(tmp_path / "x.g2o"),
                                 "--calibration", str(tmp_path)])
    assert result.exit_code == 2 and "no pose calibration" in result.output
    samples = {"features": np.ones((4, 3)), "correct": np.ones(4, bool), "top1_distance": np.zeros(4),
               "top1_right": np.ones(4, bool)}
    with pytest.raises(CalibrationError, match="both right and wrong"):
        fit_calibration(samples)
    result = runner.invoke(app, ["calibrate", "--db", str(root / "db"), "--sequence", str(root / "sim" / "00")])
    assert result.exit_code == 2 and "no session other than" in result.output
    result = runner.invoke(app, ["calibrate", "--db", str(tmp_path / "none"), "--sequence", str(root / "merged")])
    assert result.exit_code == 2 and "no place database" in result.output


def test_locate_prints_places_a_verified_pose_and_the_apr_pose(world, tmp_path):
    root, _ = world
    (tmp_path / "tiny.json").write_text(json.dumps({"model": TINY_SCR}))
    result = runner.invoke(app, ["train-pose", "--sequences", str(root / "sim" / "00"), "--out", str(tmp_path / "apr"),
                                 "--set", "epochs=1", "--set", "batch_size=8", "--cache", str(tmp_path / "cache"),
                                 "--validation", str(root / "sim" / "01"), "--config", str(tmp_path / "tiny.json")])
    assert result.exit_code == 0, result.output
    query = open_sequence(root / "sim" / "01")
    result = runner.invoke(app, ["locate", str(query.frames[4]), "--db", str(root / "db"), "--top", "3",
                                 "--pose-model", str(tmp_path / "apr")])
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output)  # the service's answer (QueryResult)
    verified, apr = answer["pose_estimates"]["verified"], answer["pose_estimates"]["apr"]
    assert len(answer["matches"]) == 3 and verified["method"] == "registration, calibrated"
    peaks = [m["verification"]["peak"] for m in answer["matches"] if m["verification"]]
    assert answer["ranked_by"] == "pose" and peaks and all(0 < peak <= 1 for peak in peaks)
    position, rotation = pose_errors(np.array(verified["pose"])[None], query.poses[4][None])
    assert position[0] < 0.3 and np.degrees(rotation[0]) < 1.0
    confidences = [m["verification"]["confidence"] for m in answer["matches"]
                   if m["verification"] and m["verification"]["verified"]]
    assert verified["confidence"] == pytest.approx(max(confidences), abs=1e-4)
    assert np.array(apr["pose"]).shape == (4, 4) and 0 <= apr["confidence"] <= 1
    assert apr["method"] == "scene-coordinates, calibrated"  # one scan: no window in the method
    best = answer["pose_estimates"]["best"]  # verified beats map-free; the database's calibration gives it
    assert best["source"] == "verified" and best["pose"] == verified["pose"] and best["calibrated"]
    assert best["confidence"] == verified["confidence"] and best["method"] == "registration, the database's calibration"
    assert json.loads((tmp_path / "apr" / "scr.json").read_text())["config"]["sensor"] == "hdl32"  # world.json

    write_kitti_poses(tmp_path / "odometry.txt", query.poses[[0, 2, 4]])
    write_times(tmp_path / "times.txt", query.times[[0, 2, 4]])
    write_times(tmp_path / "shuffled.txt", query.times[[2, 0, 4]])
    window = ["--earlier", str(query.frames[0]), "--earlier", str(query.frames[2])]
    result = runner.invoke(app, ["locate", str(query.frames[4]), "--db", str(root / "db"), "--top", "3",
                                 "--pose-model", str(tmp_path / "apr"), *window, "--odometry",
                                 str(tmp_path / "odometry.txt"), "--times", str(tmp_path / "times.txt")])
    assert result.exit_code == 0, result.output
    windowed = json.loads(result.output)["pose_estimates"]["apr"]
    assert windowed["method"] == "scene-coordinates, window of 3 scans, calibrated" and windowed["pose"] != apr["pose"]
    odometry = ["--odometry", str(tmp_path / "odometry.txt")]
    for wrong, expected in ((window, "need their poses"), (odometry, "pass those too"),
                            ([*window[:2], *odometry], "expected 2 poses"),
                            ([*window, *odometry, "--times", str(tmp_path / "shuffled.txt")], "times go backwards"),
                            ([*window, "--times", str(tmp_path / "times.txt")], "need their poses")):
        result = runner.invoke(app, ["locate", str(query.frames[4]), "--db", str(root / "db"), "--pose-model",
                                     str(tmp_path / "apr"), *wrong])
        assert result.exit_code == 2 and expected in result.output, result.output


def test_a_pose_model_of_another_map_is_refused(world, tmp_path):
    root, _ = world
    map_poses = open_sequence(root / "sim" / "00").poses.copy()
    map_poses[:, 0, 3] += 5000.0  # the same drive, 5 km away
    write_sequence(tmp_path / "far", [scan.points for scan in open_sequence(root / "sim" / "00")][:8],
                   map_poses[:8], np.arange(8) * 0.1)
    (tmp_path / "tiny.json").write_text(json.dumps({"model": TINY_SCR}))
    result = runner.invoke(app, ["train-pose", "--sequences", str(tmp_path / "far"), "--out", str(tmp_path / "apr"),
                                 "--set", "epochs=1", "--set", "batch_size=4", "--cache", str(tmp_path / "cache"),
                                 "--sensor", "hdl32", "--config", str(tmp_path / "tiny.json")])
    assert result.exit_code == 0, result.output
    query = open_sequence(root / "sim" / "01").frames[4]
    result = runner.invoke(app, ["locate", str(query), "--db", str(root / "db"), "--pose-model", str(tmp_path / "apr")])
    assert result.exit_code == 2 and "trained on a map around (5" in result.output and "places lie outside" in \
        result.output
    result = runner.invoke(app, ["train-pose", "--sequences", str(tmp_path / "far"), "--out", str(tmp_path / "apr"),
                                 "--set", "epochs=1", "--set", "batch_size=4", "--cache", str(tmp_path / "cache"),
                                 "--sensor", "hdl32", "--config", str(tmp_path / "tiny.json"),
                                 "--db", str(root / "db")])
    assert result.exit_code == 2 and "trained on a map around (5" in result.output  # the run was there: resumed
    assert not (root / "db" / "pose_model").exists()  # nothing attached


def test_places_near_the_apr_pose_are_the_ones_within_its_radius(world):
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser

    root, _ = world
    query = open_sequence(root / "sim" / "01")
    with PlaceDatabase.open(root / "db") as database:
        encoder = database_encoder(database)
        localiser = Localiser(database, encoder)
        description = encoder.describe(query.read(10).points)
        near = localiser._near_apr(description, query.poses[10], None, set())
        assert len(near) == 2
        for match in near:
            assert np.linalg.norm(match.place.pose[:2, 3] - query.poses[10][:2, 3]) <= \
                localiser.config.apr_search_radius
        again = localiser._near_apr(description, query.poses[10], None, {near[0].id})
        assert near[0].id not in {m.id for m in again}  # a place registered already is not registered again
        far = query.poses[10].copy()
        far[0, 3] += 1000.0
        assert localiser._near_apr(description, far, None, set()) == []



def test_a_later_map_free_hypothesis_is_verified_where_the_first_finds_no_place(world):
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser

    root, _ = world
    query = open_sequence(root / "sim" / "01")
    points, truth = query.read(10).points, query.poses[10]
    far = truth.copy()
    far[0, 3] += 1000.0  # a hypothesis with no place near it

    class TwoHypotheses:  # a pose model whose best hypothesis is wrong and whose second is right
        method, calibrated, place_hash = "scene-coordinates", True, None

        def predict(self, points, place=None):
            return far, 0.9

        def predict_hypotheses(self, points, place=None, keep=3):
            return [(far, 0.9), (truth, 0.4)][:keep]

    with PlaceDatabase.open(root / "db") as database:
        localiser = Localiser(database, database_encoder(database), TwoHypotheses())
        description = localiser.describe(points)
        assert localiser.locate(points, verify_top=0).apr_pose[0, 3] == far[0, 3]  # the first hypothesis answers
        found = localiser._verify_near(points, description, [far, truth], None, set())
    assert found.best is not None and len(found.candidates) >= 1
    assert all(np.linalg.norm(c.match.place.pose[:2, 3] - truth[:2, 3]) <= localiser.config.apr_search_radius
               for c in found.candidates)
    position, _ = pose_errors(found.best.world_T_query[None], truth[None])
    assert position[0] < 1.0

def test_places_are_ranked_nearest_the_verified_pose(world):
    from lidarplace.index.database import PlaceDatabase

    root, _ = world
    query = open_sequence(root / "sim" / "01")
    frames = range(0, len(query), 3)
    with PlaceDatabase.open(root / "db") as database:
        encoder = database_encoder(database)
        localiser = Localiser(database, encoder)
        answers = [localiser.locate(query.read(frame).points, top_n=5, verify_top=3) for frame in frames]
    pose_ranked = [a for a in answers if a.ranked_by == "pose"]
    assert len(pose_ranked) > len(answers) // 2
    top_metres, best_metres = [], []
    for answer, frame in zip(answers, frames, strict=True):
        distances = [m.distance for m in answer.retrieved]
        assert len(answer.matches) == len(answer.retrieved) == 5 and distances == sorted(distances)
        if answer.ranked_by == "descriptor":
            assert answer.pose_source != "verified" and answer.matches == answer.retrieved
            continue
        from_pose = [np.linalg.norm(m.place.pose[:3, 3] - answer.pose[:3, 3]) for m in answer.matches]
        assert from_pose == sorted(from_pose)
        truth = query.poses[frame][:3, 3]
        top_metres.append(np.linalg.norm(answer.matches[0].place.pose[:3, 3] - truth))
        best_metres.append(np.linalg.norm(answer.retrieved[0].place.pose[:3, 3] - truth))
    # the verified pose's nearest place is nearer the query than the descriptor's best, and never further
    assert np.mean(top_metres) < np.mean(best_metres) and all(np.less_equal(top_metres, np.add(best_metres, 1.0)))

    place = answers[0].matches[0].place
    unposed = Match(replace(place, pose=None), 0.9, 0.1)
    near, far = (Match(replace(place, pose=np.diag([1.0, 1, 1, 1]) + np.eye(4, k=3) * x), 0.5, 0.5)
                 for x in (1.0, 5.0))
    assert nearest_first([unposed, far, near], np.eye(4)) == [near, far, unposed]


def test_evaluate_pose_reports_verified_errors(world, tmp_path):
    root, _ = world
    result = runner.invoke(app, ["evaluate-pose", "--db", str(root / "db"), "--sequence", str(root / "sim" / "01"),
                                 "--out", str(tmp_path / "report"), "--every", "4", "--verify-top", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["queries"] == 10 and summary["top1_right"] > 0
    verified = summary["methods"]["verified"]["top1_right"]
    assert verified["position_median_m"] < 0.3 and verified["orientation_median_deg"] < 1.0
    best = summary["methods"]["best"]
    assert best["right"] >= summary["methods"]["verified"]["right"] > 0 and best["all"]["position_p90_m"] is not None
    assert sum(row["count"] for row in best["reliability"]) == best["all"]["count"]
    report = json.loads((tmp_path / "report" / "pose_report.json").read_text())
    assert report["methods"]["verified"]["coverage"] > 0 and report["methods"]["best"] == best
    rows = (tmp_path / "report" / "pose_answers.csv").read_text().splitlines()
    assert rows[0] == "frame,method,position_error_m,orientation_error_deg,confidence,right"
    assert len(rows) == 1 + 10 * len(summary["methods"]) and rows[1].startswith("0,verified,")
    assert rows[-1].startswith("36,best,")  # every 4th of 40 frames
    assert (tmp_path / "report" / "pose_errors.png").stat().st_size > 0
    assert (tmp_path / "report" / "trajectory.png").stat().st_size > 0
    result = runner.invoke(app, ["evaluate-pose", "--db", str(root / "db"), "--sequence", str(root / "sim" / "01"),
                                 "--out", str(tmp_path / "x"), "--top", "1", "--verify-top", "2"])
    assert result.exit_code == 2 and "--verify-top 2 exceeds --top 1" in result.output


def test_lidar_odometry_follows_the_drive_from_its_own_scans(world):
    from lidarplace.localisation.odometry import lidar_odometry

    root, _ = world
    drive = open_sequence(root / "sim" / "01")
    steps = []
    odometry = lidar_odometry(drive, progress=lambda done, total: steps.append((done, total)))
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses
    position, rotation = pose_errors(odometry, truth)
    assert np.allclose(odometry[0], np.eye(4)) and steps[-1] == (len(drive) - 1, len(drive) - 1)
    path = np.linalg.norm(np.diff(truth[:, :3, 3], axis=0), axis=1).sum()
    assert path > 20 and position.max() < 0.01 * path and np.degrees(rotation.max()) < 1.0, (path, position.max())
