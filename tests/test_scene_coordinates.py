import json

import numpy as np
import pytest
import torch
from conftest import TINY_SCR
from test_apr import _cloud, _map, _pose

from lidarplace.models.pose_common import PoseModelError, WindowError
from lidarplace.models.pose_models import attach_to_database, database_pose_model, load_pose_model
from lidarplace.models.scene_coordinates import (
    META,
    ScanWindow,
    SceneCoordinateNet,
    ScrConfig,
    WorldCells,
    grid_cells,
    grid_input,
    key_point_contrastive_loss,
    solve_pose,
    solve_poses,
    window_frames,
)
from lidarplace.scans.poses import travelled
from lidarplace.scans.preprocess import transform_points
from lidarplace.training.scene_coordinates import (
    PLOT,
    STATE,
    ScrTrainingConfig,
    prepare_views,
    train_scene_coordinates,
)

TINY = ScrConfig.from_dict(TINY_SCR)


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)


def _yaw(points: np.ndarray, yaw: float) -> np.ndarray:
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    return (points[:, :3] @ rotation.T).astype(np.float32)


def test_a_yaw_of_whole_sectors_rolls_the_polar_image_and_the_networks_cells_with_it():
    config = ScrConfig(**{**TINY.as_dict(), "classes": 5})
    points = _cloud(0, 4000)[:, :3]
    turned = _yaw(points, 3 * 2 * np.pi / config.sectors)
    image = grid_input(points, grid_cells(points, config), config)
    rolled = grid_input(turned, grid_cells(turned, config), config)
    changed = np.abs(np.roll(image, 3, axis=2) - rolled).max(axis=0) > 1e-4
    assert changed.mean() < 0.02  # a few points at sector edges move to the next sector
    net = SceneCoordinateNet(config).eval()
    cells = torch.arange(config.rings * config.sectors)[None]
    with torch.no_grad():
        logits, offsets = net(torch.from_numpy(image)[None], None, cells)
        logits_rolled, _ = net(torch.from_numpy(np.roll(image, 3, axis=2))[None], None, cells)
    moved = logits.reshape(config.rings, config.sectors, -1).roll(3, dims=1).reshape(1, -1, config.classes)
    assert torch.allclose(moved, logits_rolled, atol=1e-4)
    assert offsets.shape == (1, config.rings * config.sectors, 3)


def test_a_shift_of_whole_cells_moves_the_cartesian_image_and_the_networks_cells_with_it():
    config = ScrConfig(**{**TINY.as_dict(), "grid": "cartesian", "cell_m": 2.0, "inner_m": 0.0, "classes": 5})
    side = config.shape[0]
    assert config.shape == (side, side) and side == 2 * config.rings * config.ring_m / config.cell_m
    points = _cloud(0, 4000)[:, :3]
    shifted = points + np.float32([3 * config.cell_m, 0.0, 0.0])
    image = grid_input(points, grid_cells(points, config), config)
    moved = grid_input(shifted, grid_cells(shifted, config), config)
    assert np.allclose(image[:, :-3], moved[:, 3:], atol=1e-5)  # rows are x: three rows on
    net = SceneCoordinateNet(config).eval()
    assert net.ring is None
    cells = torch.arange(side * side)[None]
    with torch.no_grad():
        logits = net(torch.from_numpy(image)[None], None, cells)[0].reshape(side, side, -1)
        logits_moved = net(torch.from_numpy(moved)[None], None, cells)[0].reshape(side, side, -1)
    reach = sum(config.dilations)  # the receptive field's half-width: farther from the border, zeros are not seen
    inner = slice(reach, side - reach)
    assert torch.allclose(logits[reach:side - reach - 3, inner], logits_moved[reach + 3:side - reach, inner], atol=1e-4)
    assert not torch.allclose(logits[reach:side - reach - 3, inner], logits_moved[reach:side - reach - 3, inner],
                              atol=1e-4)


def test_world_cells_label_the_squares_training_points_fell_into():
    classes = WorldCells.of(np.array([[0.5, 0.5], [9.0, 0.2], [20.0, 30.0]]), 8.0)
    labels = classes.labels(np.array([[1.0, 1.0], [9.5, 1.0], [20.5, 31.0], [100.0, 100.0], [-50.0, 0.0]]))
    assert labels[3] == -1 and labels[4] == -1 and len(set(labels[:3])) == 3
    assert np.all(np.abs(classes.centres[labels[:3]] - [[1.0, 1.0], [9.5, 1.0], [20.5, 31.0]]) <= 4.0)


def test_pose_is_solved_from_correspondences_with_outliers():
    rng = np.random.default_rng(0)
    source = rng.uniform(-40, 40, (400, 3))
    truth = _pose(120.0, -35.0, 2.5)
    target = transform_points(source, truth)[:, :3] + rng.normal(0, 0.2, (400, 3))
    wrong = rng.random(400) < 0.6
    target[wrong] = rng.uniform(-200, 200, (wrong.sum(), 3))
    pose, inliers = solve_pose(source, target, TINY, rng)
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.2
    assert np.degrees(np.arccos(np.clip((np.trace(pose[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1))) < 0.5
    assert abs(inliers - (~wrong).sum()) < 20
    assert solve_pose(source[:2], target[:2], TINY, rng)[1] == 0
    weights = np.where(wrong, 0.0, 1.0)  # probabilities that underflowed: fewer non-zero than referees drawn
    pose, _ = solve_pose(source[:300], target[:300], TINY, rng, weights[:300])
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.3



def test_a_second_hypothesis_is_the_other_pose_the_correspondences_support():
    rng = np.random.default_rng(1)
    source = rng.uniform(-40, 40, (600, 3))
    right, twin = _pose(50.0, 10.0, 0.3), _pose(47.0, 12.0, 0.3 + np.pi)  # the other lane, turned around
    target = transform_points(source, right)[:, :3]
    other = rng.random(600) < 0.4
    target[other] = transform_points(source[other], twin)[:, :3]
    (first, first_inliers), (second, second_inliers) = solve_poses(source, target, TINY, rng, keep=2)
    assert np.linalg.norm(first[:3, 3] - right[:3, 3]) < 0.1 and first_inliers > second_inliers
    assert np.linalg.norm(second[:3, 3] - twin[:3, 3]) < 0.1 and abs(second_inliers - other.sum()) < 20
    assert len(solve_poses(source[~other], target[~other], TINY, rng, keep=3)) <= 3

def test_moved_views_keep_their_points_where_they_are_in_the_world(tmp_path):
    _, poses = _map(tmp_path / "map", 2)
    config = ScrTrainingConfig(views=3, model=TINY)
    views = prepare_views(tmp_path / "map", config, True, tmp_path / "cache")
    assert len(views.images) == 6 and views.places is None
    for view in range(6):
        occupied = views.counts[view] > 0
        world = transform_points(views.centroids[view][occupied], views.poses[view])[:, :3]
        assert np.allclose(world, views.world[view][occupied], atol=1e-3)
    assert not np.allclose(views.poses[0], poses[0])
    motions = [np.linalg.inv(poses[frame]) @ pose for frame, pose in zip(views.frames, views.poses, strict=True)]
    tilts = [np.degrees(np.arccos(np.clip(motion[2, 2], -1, 1))) for motion in motions]
    assert 0 < max(tilts) <= np.hypot(config.tilt_deg, config.tilt_deg) + 1e-6  # roll and pitch up to tilt_deg
    assert all(abs(motion[2, 3]) <= config.lift and np.abs(motion[:2, 3]).max() <= config.translation
               for motion in motions)
    again = prepare_views(tmp_path / "map", config, True, tmp_path / "cache")
    assert np.array_equal(again.images, views.images) and len(list((tmp_path / "cache").glob("*.npz"))) == 1
    driven = prepare_views(tmp_path / "map", config, False, tmp_path / "cache")
    assert np.allclose(driven.poses, poses)


def test_train_keeps_the_best_epoch_resumes_saves_loads_and_attaches(tmp_path):
    clouds, _ = _map(tmp_path / "map")
    _map(tmp_path / "val")
    config = ScrTrainingConfig(epochs=2, batch_size=4, views=2, cells_per_scan=16, model=TINY)
    cache = tmp_path / "cache"
    model = train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", config, tmp_path / "val", cache)
    history = model.info["history"]
    assert model.info["epochs"] == 2 and np.isfinite(history[-1]["loss"])
    best = min(history, key=lambda r: r["validation"]["position_median_m"] + r["validation"]["orientation_median_deg"])
    assert model.info["best_epoch"] == best["epoch"] and model.calibrated
    assert (tmp_path / "scr" / PLOT).stat().st_size > 1000 and (tmp_path / "scr" / STATE).is_file()
    pose, confidence = model.predict(clouds[0])
    assert pose.shape == (4, 4) and 0.0 <= confidence <= 1.0
    loaded = load_pose_model(tmp_path / "scr")
    assert loaded.method == "scene-coordinates" and np.allclose(loaded.predict(clouds[0])[0], pose, atol=1e-5)

    resumed = train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
        epochs=3, batch_size=4, views=2, cells_per_scan=16, model=TINY), tmp_path / "val", cache)
    assert [row["epoch"] for row in resumed.info["history"]] == [1, 2, 3]
    assert resumed.info["history"][:2] == history
    with pytest.raises(PoseModelError, match="other training options"):
        train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
            epochs=3, batch_size=3, views=2, cells_per_scan=16, model=TINY), tmp_path / "val", cache)

    assert model.window == loaded.window and model.window.scans == 5 and model.window.confidence.calibrated
    assert model.info["window_confidence_fitted_on"]["frames"] == 6
    window_pose, window_confidence = loaded.predict_window(clouds[:3], np.linalg.inv(_pose(4.0, 1.0, 0.2)) @ np.stack(
        [_pose(0.0, 0.0, 0.0), _pose(2.0, 0.5, 0.1), _pose(4.0, 1.0, 0.2)]))
    assert window_pose.shape == (4, 4) and 0.0 <= window_confidence <= 1.0

    attach_to_database(tmp_path / "scr", tmp_path / "db")
    assert database_pose_model(tmp_path / "db").method == "scene-coordinates"
    meta = json.loads((tmp_path / "scr" / META).read_text())
    (tmp_path / "scr" / META).write_text(json.dumps({**meta, "format": "lidarplace-scr/0"}))
    with pytest.raises(PoseModelError, match="format"):
        load_pose_model(tmp_path / "scr")


def test_bad_scans_and_configs_are_refused(tmp_path):
    _map(tmp_path / "map", 4)
    model = train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
        epochs=1, batch_size=4, views=1, cells_per_scan=8, model=TINY), cache_dir=tmp_path / "cache")
    with pytest.raises(PoseModelError, match="non-empty"):
        model.predict(np.zeros((0, 4), np.float32))
    cube = np.random.default_rng(0).uniform(-20, 20, (5000, 3)).astype(np.float32)
    with pytest.raises(PoseModelError, match="does not look like one of the pose model's sensor"):
        model.predict(cube)
    assert not model.calibrated  # no validation session: the confidence is the inlier share
    with pytest.raises(PoseModelError, match="positive"):
        ScrConfig(rings=0)
    with pytest.raises(PoseModelError, match="grid must be"):
        ScrConfig(grid="hexagonal")
    with pytest.raises(PoseModelError, match="views"):
        ScrTrainingConfig(views=0).check()
    with pytest.raises(PoseModelError, match="classes"):
        SceneCoordinateNet(TINY)


def test_points_within_the_inner_radius_get_no_cell():
    config = ScrConfig(**{**TINY.as_dict(), "inner_m": 5.0})
    points = np.array([[3.0, 3.0, 0.0], [0.0, -4.9, 0.0], [5.1, 0.0, 0.0], [0.0, 8.0, 1.0]], np.float32)
    cells = grid_cells(points, config)
    assert list(cells[:2]) == [-1, -1] and np.all(cells[2:] >= 0)
    assert np.all(grid_cells(points, ScrConfig(**{**TINY.as_dict(), "inner_m": 0.0})) >= 0)
    assert ScrConfig().inner_m == 6.0 and ScrConfig(sensor="livox-avia").inner_m == 0.0  # rings of ground returns
    # are a spinning sensor's
    with pytest.raises(PoseModelError, match="inner_m"):
        ScrConfig(inner_m=-1.0)


def test_key_point_contrastive_loss_rewards_cells_that_stay_apart():
    config = ScrConfig(**{**TINY.as_dict(), "classes": 5, "contrastive_dim": 16})
    net = SceneCoordinateNet(config)
    generator = torch.Generator().manual_seed(0)
    cells = torch.arange(32)[None]
    alike = torch.ones(1, 32, config.width)
    apart = torch.randn(1, 32, config.width, generator=generator).abs() * 3
    loss_alike = key_point_contrastive_loss(net, alike, cells, 0.15, generator)
    assert key_point_contrastive_loss(net, apart, cells, 0.15, generator) < loss_alike
    assert abs(loss_alike.item() - np.log(2 * 31)) < 0.05  # every negative as close as the positive
    one_cell = torch.zeros(1, 32, dtype=torch.long)
    assert key_point_contrastive_loss(net, apart, one_cell, 0.15, generator).item() == 0.0
    with pytest.raises(PoseModelError, match="KP-CL"):
        ScrTrainingConfig(contrastive_weight=2.0).check()


def test_train_pose_command_trains_with_kp_cl(tmp_path):
    from typer.testing import CliRunner

    from lidarplace.clients.cli import app

    _map(tmp_path / "map", 4)
    (tmp_path / "tiny.json").write_text(json.dumps({"model": TINY_SCR}))
    result = CliRunner().invoke(app, [
        "train-pose", "--sequences", str(tmp_path / "map"), "--set", "epochs=1", "--set", "batch_size=2", "--set",
        "contrastive_weight=2",
        "--config", str(tmp_path / "tiny.json"), "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "scr")])
    assert result.exit_code == 0, result.output
    meta = json.loads((tmp_path / "scr" / META).read_text())
    assert meta["training"]["options"]["contrastive_weight"] == 2.0 and meta["config"]["contrastive_dim"] == 128
    assert np.isfinite(meta["training"]["history"][0]["loss"])


def test_a_window_takes_the_last_frame_at_least_each_spacing_back_along_the_path():
    poses = np.stack([_pose(float(x), 0.0, 0.0) for x in range(101)])
    path = travelled(poses)
    assert path[-1] == 100.0
    window = ScanWindow(5, 15.0)
    assert window_frames(path, 60, window) == [0, 15, 30, 45, 60]
    assert window_frames(path, 20, window) == [5, 20] and window_frames(path, 0, window) == [0]
    assert window_frames(path, 100, ScanWindow(3, 14.5)) == [71, 85, 100]
    with pytest.raises(WindowError, match="at least 2 scans"):
        ScanWindow(1, 15.0)
    with pytest.raises(WindowError, match="positive spacing"):
        ScanWindow(3, 0.0)


class _KnownCorrespondences:
    """The correspondences a network would give, fixed: for the window's maths alone."""

    def __init__(self, per_scan):
        self.per_scan = iter(per_scan)

    def __call__(self, image, place, centroids, counts):
        source, world = next(self.per_scan)
        return source, world, np.ones(len(source)), len(source)


def test_a_window_solves_the_newest_scan_from_all_its_scans_correspondences(tmp_path):
    _map(tmp_path / "map", 4)
    model = train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
        epochs=1, batch_size=4, views=1, cells_per_scan=8, model=TINY), cache_dir=tmp_path / "cache")
    rng = np.random.default_rng(3)
    truth = [_pose(0.0, 0.0, 0.0), _pose(15.0, 2.0, 0.4)]  # world_T_sensor of an earlier scan and the newest
    alias = _pose(-40.0, 30.0, 2.5)  # where the newest scan's own cells mostly point

    def cells(pose, right, wrong):
        source = rng.uniform(-30, 30, (right + wrong, 3))
        world = source @ pose[:3, :3].T + pose[:3, 3]
        world[right:] = source[right:] @ alias[:3, :3].T + alias[:3, 3]
        return source, world

    earlier, newest = cells(truth[0], 60, 0), cells(truth[1], 20, 40)
    inputs = [(None, None, None)] * 2
    model.scan_correspondences = _KnownCorrespondences([newest])
    alone = model.window_correspondences(inputs[:1], None, np.eye(4)[None])
    assert np.linalg.norm(alone.poses[0][:2, 3] - alias[:2, 3]) < 0.1  # one scan: the alias has the most cells
    model.scan_correspondences = _KnownCorrespondences([earlier, newest])
    together = model.window_correspondences(inputs, None, np.linalg.inv(truth[1]) @ np.stack(truth))
    assert np.allclose(together.poses[0], truth[1], atol=1e-6) and together.inliers[0] == 80
    assert together.cells[0] == 120


def test_windows_are_refused_where_the_model_has_none_or_the_poses_do_not_fit(tmp_path):
    clouds, _ = _map(tmp_path / "map", 4)
    model = train_scene_coordinates([tmp_path / "map"], tmp_path / "scr", ScrTrainingConfig(
        epochs=1, batch_size=4, views=1, cells_per_scan=8, window_scans=3, model=TINY), cache_dir=tmp_path / "cache")
    assert model.window == ScanWindow(3, 15.0) and not model.window.confidence.calibrated  # no validation session
    three = np.repeat(np.eye(4)[None], 3, axis=0)
    with pytest.raises(WindowError, match="at most 3"):
        model.predict_window(clouds[:4], np.repeat(np.eye(4)[None], 4, axis=0))
    with pytest.raises(WindowError, match="one 4x4 pose per scan"):
        model.predict_window(clouds[:3], three[:2])
    assert np.allclose(model.predict_window(clouds[:1], three[:1])[0], model.predict(clouds[0])[0])
    unwindowed = train_scene_coordinates([tmp_path / "map"], tmp_path / "one", ScrTrainingConfig(
        epochs=1, batch_size=4, views=1, cells_per_scan=8, window_scans=0, model=TINY), cache_dir=tmp_path / "cache")
    assert load_pose_model(tmp_path / "one").window is None
    with pytest.raises(WindowError, match="takes one scan"):
        unwindowed.predict_window(clouds[:2], three[:2])
    with pytest.raises(WindowError, match="at least 2 scans"):
        ScrTrainingConfig(window_scans=1).check()
