from dataclasses import replace

import numpy as np
import pytest

from lidarplace.index import Place, PlaceDatabase
from lidarplace.index.database import Match
from lidarplace.index.errors import DatabaseError
from lidarplace.localisation.place_scans import PlaceScans, downsample
from lidarplace.localisation.verify import (
    Calibration,
    QueryRegistration,
    RegistrationConfig,
    VerificationError,
    confidence_features,
    default_probability,
    register,
    registration_quality,
    scancontext_yaw,
    verify,
    yaw_matrix,
)
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.io import read_scan
from lidarplace.scans.preprocess import CloudError, transform_points


@pytest.fixture(scope="module")
def kitti_pair(real_data):
    folder = real_data / "kitti08_pair"
    return (downsample(read_scan(folder / "000720.bin").xyz), downsample(read_scan(folder / "001500.bin").xyz))


def test_kitti08_revisit_recovers_149_degrees_and_2_3_m(kitti_pair):
    query, place = kitti_pair
    registration = register(query, place)
    assert np.degrees(registration.yaw) == pytest.approx(149.0, abs=1.5)
    assert registration.translation == pytest.approx(2.3, abs=0.3)
    assert registration.fitness > 0.8
    assert registration.inlier_rmse < 0.25
    # the reverse registration is the inverse transform
    back = register(place, query)
    assert np.allclose(back.place_T_query @ registration.place_T_query, np.eye(4), atol=0.1)


@pytest.mark.parametrize("method", ["small-gicp", "point-to-plane"])
def test_a_query_registered_onto_several_places_gives_what_each_registration_alone_gives(kitti_pair, method):
    query, place = kitti_pair
    config = RegistrationConfig(method=method, voxel_sizes=(2.0, 1.0))
    other = transform_points(place, yaw_matrix(0.3))
    registrar = QueryRegistration(query, config)
    for target in (place, other, place):
        reused, alone = registrar.onto(target), register(query, target, config=config)
        # open3d's parallel sums differ between two runs in the last bit
        assert np.allclose(reused.place_T_query, alone.place_T_query, rtol=0, atol=1e-9)
        assert reused.fitness == pytest.approx(alone.fitness, abs=1e-9)
        assert reused.peak == pytest.approx(alone.peak, abs=1e-9)


def test_scancontext_yaw_sign_matches_the_registration(kitti_pair):
    query, place = kitti_pair
    assert np.degrees(scancontext_yaw(query, place)) == pytest.approx(150.0, abs=6.1)
    assert np.degrees(scancontext_yaw(place, query)) == pytest.approx(-150.0, abs=6.1)


def test_the_methods_agree(kitti_pair):
    query, place = kitti_pair
    gicp = register(query, place, config=RegistrationConfig(method="gicp", voxel_sizes=(1.0, 0.5)))
    plane = register(query, place, config=RegistrationConfig(method="point-to-plane", voxel_sizes=(1.0, 0.5)))
    assert np.allclose(gicp.place_T_query[:3, 3], plane.place_T_query[:3, 3], atol=0.2)
    assert gicp.yaw == pytest.approx(plane.yaw, abs=np.radians(1.0))
    small = register(query, place)  # small_gicp at its own voxels, 2 and 1 m
    assert RegistrationConfig().method == "small-gicp" and RegistrationConfig().voxel_sizes == (2.0, 1.0)
    plane = register(query, place, config=RegistrationConfig(method="point-to-plane"))
    assert np.allclose(small.place_T_query[:3, 3], plane.place_T_query[:3, 3], atol=0.1)
    assert small.yaw == pytest.approx(plane.yaw, abs=np.radians(0.3))
    assert small.fitness == pytest.approx(plane.fitness, abs=0.01)


def test_quality_is_open3ds_evaluation_and_information(kitti_pair):
    import open3d as o3d

    query, place = kitti_pair
    transform = register(query, place).place_T_query
    fitness, rmse, information, _ = registration_quality(query, place, transform, 0.5)
    source, target = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.astype(np.float64))) for c in kitti_pair)
    registration = o3d.pipelines.registration
    expected = registration.evaluate_registration(source, target, 0.5, transform)
    assert fitness == pytest.approx(expected.fitness) and rmse == pytest.approx(expected.inlier_rmse)
    expected = registration.get_information_matrix_from_point_clouds(source, target, 0.5, transform)
    assert np.allclose(information, expected, rtol=1e-9)
    fitness, rmse, information, peak = registration_quality(query, place + 100.0, transform, 0.5)  # nothing near
    assert fitness == peak == rmse == 0.0 and not information.any()


def test_uncalibrated_verification_takes_a_sharp_peak_or_a_high_fitness(kitti_pair, real_data):
    """KITTI 08 720 -> 1500 (the same place) against KITTI 00 frame 94 (another): the right alignment loses
    over a third of its fitness 2 m off, the wrong one about a tenth. A 16-beam sensor's right alignment has a
    low fitness and a sharp peak, and is verified by its peak."""
    query, place = kitti_pair
    other = downsample(read_scan(real_data / "kitti00" / "000094.bin").xyz)
    right, wrong = register(query, place), register(query, other)
    assert right.peak > 0.3 and wrong.peak < 0.2 and right.fitness > 0.6 > wrong.fitness
    uncalibrated = Calibration()
    assert uncalibrated.confidence(right, 0.1) >= uncalibrated.confidence_threshold
    assert uncalibrated.confidence(wrong, 0.1) < uncalibrated.confidence_threshold
    assert uncalibrated.confidence(replace(right, fitness=0.3, peak=0.55), 0.1) == pytest.approx(0.66)
    assert uncalibrated.confidence(replace(right, fitness=0.5, peak=0.4), 0.1) == pytest.approx(0.5)
    assert uncalibrated.confidence(replace(right, fitness=0.15, peak=0.6), 0.1) == pytest.approx(0.15)


def test_the_default_confidence_is_a_probability_high_for_a_right_alignment_low_for_a_wrong_one(kitti_pair,
                                                                                                   real_data):
    query, place = kitti_pair
    other = downsample(read_scan(real_data / "kitti00" / "000094.bin").xyz)
    right, wrong = register(query, place), register(query, other)
    uncalibrated = Calibration()
    assert uncalibrated.probability(right, 0.1) >= 0.9 and uncalibrated.probability(wrong, 0.1) < 0.1
    assert uncalibrated.probability(right, 0.1) == default_probability(confidence_features(right))
    grid = np.stack(np.meshgrid(np.linspace(0, 1, 6), np.linspace(-1, 1, 5), np.linspace(0, 2, 5)), -1)
    probabilities = np.array([default_probability(features) for features in grid.reshape(-1, 3)])
    assert np.all((probabilities >= 0) & (probabilities <= 1)) and probabilities.min() < 0.1 < 0.9 < \
        probabilities.max()
    calibrated = Calibration(calibrated=True, coefficients=(10.0, -5.0, -1.0), intercept=-5.0)
    assert calibrated.probability(right, 0.1) == calibrated.confidence(right, 0.1)  # the database's model wins


def test_known_transform_of_a_real_scan_is_recovered(kitti_pair):
    place = kitti_pair[1]
    truth = yaw_matrix(np.radians(40.0))
    truth[:3, 3] = [1.5, -0.8, 0.1]
    query = transform_points(place, np.linalg.inv(truth))  # place_T_query = truth
    registration = register(query, place)
    assert np.allclose(registration.place_T_query[:3, 3], truth[:3, 3], atol=0.05)
    assert np.degrees(registration.yaw) == pytest.approx(40.0, abs=0.3)
    assert registration.fitness > 0.95


def test_yaw_hypotheses_recover_from_a_wrong_initial_yaw(kitti_pair):
    query, place = kitti_pair
    wrong = np.radians(150.0 - 90.0)
    stuck = register(query, place, wrong, RegistrationConfig(voxel_sizes=(1.0, 0.5)))
    found = register(query, place, wrong, RegistrationConfig(voxel_sizes=(1.0, 0.5), yaw_hypotheses=4))
    assert abs(np.degrees(stuck.yaw) - 148.6) > 10.0
    assert np.degrees(found.yaw) == pytest.approx(148.6, abs=1.0) and found.fitness > stuck.fitness
    with pytest.raises(VerificationError, match="yaw_hypotheses"):
        RegistrationConfig(yaw_hypotheses=0)


def test_different_places_register_with_low_fitness(kitti_pair, real_data):
    other = downsample(read_scan(real_data / "kitti00" / "000094.bin").xyz)
    wrong = register(kitti_pair[0], other)
    right = register(kitti_pair[0], kitti_pair[1])
    assert wrong.fitness < 0.5 < right.fitness


def test_bad_input_is_refused(kitti_pair):
    with pytest.raises(CloudError, match="query cloud"):
        register(np.zeros((0, 3), np.float32), kitti_pair[1])
    with pytest.raises(VerificationError, match="too few points"):
        register(np.zeros((5, 3), np.float32), kitti_pair[1])
    with pytest.raises(VerificationError, match="ICP method 'ndt'; expected one of small-gicp"):
        RegistrationConfig(method="ndt")
    with pytest.raises(VerificationError, match="threads"):
        RegistrationConfig(threads=0)
    with pytest.raises(VerificationError, match="voxel_sizes"):
        RegistrationConfig(voxel_sizes=(0.5, 0.0))


def _database(tmp_path, folder, frames):
    encoder = ScanContext()
    database = PlaceDatabase.create(tmp_path / "db", encoder)
    places = []
    for frame, name in enumerate(frames):
        points = read_scan(folder / name).points
        places.append(Place(session="s", frame=frame, vector=encoder.encode(points),
                            payload=encoder.describe(points).payload, pose=np.eye(4), source=str(folder / name)))
    database.add(places)
    return database, encoder


def test_verify_reports_world_pose_and_falls_back_to_source_files(tmp_path, real_data):
    folder = real_data / "kitti08_pair"
    database, encoder = _database(tmp_path, folder, ["001500.bin"])
    query = read_scan(folder / "000720.bin").points
    with database:
        matches = database.search_descriptions(encoder, [encoder.describe(query)], k=1)[0]
        scans = PlaceScans(tmp_path / "db")
        result = verify(query, matches, scans)  # no stored copy: read from the place's source file
        assert not result.calibrated
        best = result.best
        assert best is not None and best.verified and best.confidence == best.registration.fitness
        assert np.allclose(best.world_T_query, best.registration.place_T_query)
        scans.save("s", 0, read_scan(folder / "001500.bin").xyz)
        assert scans.has("s", 0) and scans.voxel_size == 0.25
        again = verify(query, matches, scans)
        assert np.allclose(again.best.registration.place_T_query, best.registration.place_T_query, atol=0.05)


def test_a_calibration_decides_and_round_trips(tmp_path, real_data):
    folder = real_data / "kitti08_pair"
    database, encoder = _database(tmp_path, folder, ["001500.bin"])
    strict = Calibration(calibrated=True, coefficients=(10.0, -5.0, -1.0), intercept=-9.9, confidence_threshold=0.5)
    strict.save(tmp_path / "db")
    loaded = Calibration.load(tmp_path / "db")
    assert loaded == strict
    query = read_scan(folder / "000720.bin").points
    with database:
        matches = database.search_descriptions(encoder, [encoder.describe(query)], k=1)[0]
    result = verify(query, matches, PlaceScans(tmp_path / "db"), loaded)
    assert result.calibrated and result.best is None  # fitness ~0.9 scores below 0.5 under this model
    assert 0 < result.candidates[0].confidence < 0.5
    (tmp_path / "db" / "pose_calibration.json").write_text("{}")
    with pytest.raises(DatabaseError, match="not a pose calibration"):
        Calibration.load(tmp_path / "db")


def test_missing_scan_is_a_clear_error(tmp_path, real_data):
    place = Place(session="s", frame=3, vector=np.ones(20, np.float32), source=str(tmp_path / "gone.bin"))
    match = Match(place, 1.0, 0.0, None)
    with pytest.raises(DatabaseError, match="no stored scan copy"):
        verify(read_scan(real_data / "kitti08_pair" / "000720.bin").points, [match], PlaceScans(tmp_path))
    with pytest.raises(VerificationError, match="prior yaws"):
        verify(np.ones((20, 3), np.float32), [match], PlaceScans(tmp_path), prior_yaws=[])
    with pytest.raises(DatabaseError, match="cannot name a folder"):
        PlaceScans(tmp_path).save("../x", 0, np.ones((20, 3), np.float32))


def test_place_scans_command_keeps_copies_once(tmp_path, real_data):
    import json

    from typer.testing import CliRunner

    from lidarplace.clients.cli import app
    from lidarplace.index.build import build_database
    from lidarplace.scans.sequence import write_sequence

    folder = real_data / "kitti08_pair"
    scans = [read_scan(folder / name).points for name in ("000720.bin", "001500.bin")]
    write_sequence(tmp_path / "pair", scans, np.repeat(np.eye(4)[None], 2, axis=0), np.array([0.0, 80.0]))
    build_database(tmp_path / "pair", tmp_path / "db", ScanContext())
    runner = CliRunner()
    arguments = ["place-scans", "--db", str(tmp_path / "db"), "--sequence", str(tmp_path / "pair")]
    result = runner.invoke(app, arguments)
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.splitlines()[-1])["written"] == 2
    with np.load(tmp_path / "db" / "place_scans" / "pair" / "000001.npz") as stored:
        centimetres = stored["centimetres"]
    assert centimetres.dtype == np.int16 and centimetres.shape[1] == 3 and 10_000 < len(centimetres) < len(scans[1])
    assert json.loads(runner.invoke(app, arguments).output.splitlines()[-1])["written"] == 0
    result = runner.invoke(app, [*arguments, "--voxel", "0"])
    assert result.exit_code == 2 and "--voxel must be positive" in result.output
    result = runner.invoke(app, [*arguments, "--session", "other"])
    assert result.exit_code == 2 and "no places of session 'other'" in result.output
