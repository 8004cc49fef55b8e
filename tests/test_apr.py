import json

import numpy as np
import pytest
import torch
from conftest import TINY_APR

from lidarplace.models.apr import (
    AprNet,
    batch_groups,
    head_spreads,
    prepare_inputs,
    sample_groups,
    spatial_labels,
)
from lidarplace.models.apr_config import PRESETS, AprConfig, AprError, preset
from lidarplace.models.pose_common import (
    PoseModelError,
    PoseNormalisation,
    log_quaternion,
    rotation_from_log_quaternion,
)
from lidarplace.models.pose_models import attach_to_database, database_pose_model, load_pose_model
from lidarplace.scans.preprocess import transform_points
from lidarplace.scans.sensors import get_sensor
from lidarplace.scans.sequence import open_sequence, write_sequence
from lidarplace.training.apr import (
    PLOT,
    STATE,
    Augmentation,
    TrainingConfig,
    augment,
    augmentation_transform,
    fit_confidence,
    lateral_view,
    prepare_sequence,
    rft_frames,
    train_pose_model,
    trajectory_anchors,
)

TINY = AprConfig(**TINY_APR)


def _cloud(seed: int, count: int = 2000) -> np.ndarray:
    """Returns at the HDL-64's beam elevations, all around, 3 to 40 m away."""
    rng = np.random.default_rng(seed)
    elevation = rng.choice(get_sensor("hdl64").elevations(), count)
    azimuth, distance = rng.uniform(-np.pi, np.pi, count), rng.uniform(3.0, 40.0, count)
    xyz = distance[:, None] * np.column_stack([np.cos(elevation) * np.cos(azimuth),
                                               np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return np.hstack([xyz, rng.uniform(0, 1, (count, 1))]).astype(np.float32)


def _pose(x: float, y: float, yaw: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = [x, y, 1.7]
    return pose


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)  # at most 2; one is much faster while other work shares the cores


@pytest.mark.parametrize("seed", range(4))
def test_ssda_augmentation_keeps_every_point_where_it_is_in_the_world(seed):
    rng = np.random.default_rng(seed)
    points, pose = _cloud(seed, 200), _pose(10.0, -4.0, 0.7)
    transform = augmentation_transform(rng, Augmentation(reversal=0.5))
    moved_points, moved_pose = augment(points, pose, transform)
    assert np.allclose(transform_points(moved_points, moved_pose)[:, :3], transform_points(points, pose)[:, :3],
                       atol=1e-3)
    assert np.allclose(moved_points[:, 3], points[:, 3])
    assert np.all(np.abs(transform[:3, 3]) <= [3.0, 3.0, 1.0])
    assert not np.allclose(moved_pose, pose)


def test_reversal_turns_the_sensor_around():
    transform = augmentation_transform(np.random.default_rng(0), Augmentation(rotation=(0, 0, 0), reversal=1.0))
    assert np.allclose(transform[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-9)


def test_lateral_view_moves_the_pose_and_drops_hidden_points():
    # a near wall at x = 10 m hides, from the moved sensor, the points straight behind it on a far wall at 20 m
    ys, zs = np.meshgrid(np.linspace(-1, 1, 41), np.linspace(-0.5, 0.5, 21))
    near = np.stack([np.full(ys.size, 10.0), ys.ravel() + 2.0, zs.ravel()], axis=1)
    far = np.stack([np.full(ys.size, 20.0), 2.0 * ys.ravel() + 4.0, zs.ravel()], axis=1)
    points = np.vstack([near, far]).astype(np.float32)
    pose = _pose(5.0, 5.0, 0.3)
    view, moved_pose = lateral_view(points, pose, 2.0, "hdl64")
    assert np.allclose(np.linalg.inv(pose) @ moved_pose[:, 3], [0.0, 2.0, 0.0, 1.0])
    world = transform_points(view, moved_pose)[:, :3]
    original = transform_points(points, pose)[:, :3]
    assert np.abs(world[:, None] - original[None]).sum(axis=2).min(axis=1).max() < 1e-3  # kept points stay put
    hidden = (np.abs(view[:, 1]) < 0.9 * view[:, 0] / 10.0) & (view[:, 0] > 15.0)  # behind the near wall
    assert len(view) < len(points) and not hidden.any()


def test_log_quaternion_and_normalisation_round_trip():
    poses = np.stack([_pose(100 + 5 * i, -20 + 2 * i, 0.4 * i - 3.0) for i in range(6)])
    assert np.allclose(rotation_from_log_quaternion(log_quaternion(poses[:, :3, :3])), poses[:, :3, :3])
    normalisation = PoseNormalisation.of(poses)
    targets = normalisation.targets(poses)
    assert np.abs(targets[:, :3]).max() <= 1.0 + 1e-6
    assert np.allclose(normalisation.poses(targets), poses, atol=1e-4)


def test_groups_keep_neighbours_within_the_radius_and_do_not_move_with_the_sensor():
    config = AprConfig(points=4, point_scale=1.0, set_abstraction=((1, 1.0, 4, (8,)),))
    xyz = np.array([[0.0, 0, 0], [0.5, 0, 0], [5.0, 0, 0], [0.9, 0, 0]])
    (centres, neighbours), = sample_groups(xyz, config, seed=0)
    centre = xyz[centres[0]]
    inside = {i for i in range(4) if np.linalg.norm(xyz[i] - centre) <= 1.0}
    assert set(neighbours[0].tolist()) == inside and neighbours[0][0] == centres[0]  # the rest: the nearest
    cloud = _cloud(5, 500)[:, :3]
    moved = transform_points(cloud, _pose(30.0, -7.0, 2.1))
    for (c1, n1), (c2, n2) in zip(sample_groups(cloud, TINY), sample_groups(moved, TINY), strict=True):
        assert np.array_equal(c1, c2) and (n1 is None or np.array_equal(np.sort(n1), np.sort(n2)))


def test_presets_hold_the_papers_sizes():
    paper = PRESETS["paper"]
    assert paper.points == 4096 and paper.feature_dim == 512 and paper.cross_attention_heads == 8
    assert [level[:3] for level in paper.set_abstraction] == [(384, 0.2, 24), (64, 0.4, 48), (64, None, None)]
    assert paper.set_abstraction[2][3] == (256, 512, 1024) and paper.point_scale == 80.0
    assert preset("cpu", sensor="vlp16").sensor == "vlp16"
    with pytest.raises(AprError, match="unknown APR preset"):
        preset("huge")
    with pytest.raises(AprError, match="keeps the"):
        AprConfig(points=128, set_abstraction=((32, 0.1, 8, (8,)), (16, None, None, (8,))))


TINY_RANDLA = TINY.model_copy(update={"point_backbone": "randla", "randla_levels": ((8, 16, 4), (8, 32, 4))})


def test_randla_groups_keep_a_random_share_with_each_points_nearest_and_do_not_move_with_the_sensor():
    cloud = _cloud(5, 500)[:, :3]
    groups = sample_groups(cloud, TINY_RANDLA, seed=3)
    (kept, nearest), (kept2, nearest2) = groups
    assert kept.shape == (125,) and len(set(kept.tolist())) == 125 and nearest.shape == (500, 8)
    assert kept2.shape == (31,) and nearest2.shape == (125, 8)
    assert np.array_equal(nearest[:, 0], np.arange(500))  # each point is its own nearest
    distance = np.linalg.norm(cloud[nearest] - cloud[:, None], axis=2)
    assert np.all(distance[:, -1:] >= distance[:, :-1] - 1e-9)
    farther = np.sort(np.linalg.norm(cloud[None] - cloud[:, None], axis=2), axis=1)[:, 8]
    assert np.all(distance[:, -1] <= farther + 1e-9)  # none nearer was left out
    moved = transform_points(cloud, _pose(30.0, -7.0, 2.1))
    for (k1, n1), (k2, n2) in zip(groups, sample_groups(moved, TINY_RANDLA, seed=3), strict=True):
        assert np.array_equal(k1, k2) and np.array_equal(np.sort(n1), np.sort(n2))
    assert not np.array_equal(kept, sample_groups(cloud, TINY_RANDLA, seed=4)[0][0])
    with pytest.raises(AprError, match="point_backbone"):
        AprConfig(point_backbone="dgcnn")
    with pytest.raises(AprError, match="randla_levels"):
        AprConfig(randla_levels=((16, 0, 4),))


@pytest.mark.parametrize("config", [TINY, TINY_RANDLA], ids=["pointnet++", "randla"])
def test_model_shapes_and_one_batch_is_learnt(config):
    torch.manual_seed(0)
    net = AprNet(config)
    inputs = [prepare_inputs(_cloud(i), config) for i in range(4)]
    points = torch.as_tensor(np.stack([i[0] for i in inputs]))
    images = torch.as_tensor(np.stack([i[1] for i in inputs]))
    groups = batch_groups([sample_groups(i[0], config) for i in inputs])
    assert points.shape == (4, 128, 3) and images.shape == (4, 2, 16, 64)
    target = torch.randn(4, 6) * 0.5
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(20):
        outputs = net(points, images, groups)
        assert set(outputs) == {"point", "range", "fused", "scene"} and outputs["scene"].shape == (4, 8, 3)
        assert all(outputs[name].shape == (4, 6) for name in ("point", "range", "fused"))
        loss = net.loss(outputs, target)
        optimiser.zero_grad()
        loss.backward()
        assert net.alpha.grad is not None and net.beta.grad is not None
        optimiser.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


def test_bad_configs_are_refused():
    with pytest.raises(AprError, match="multiple of attention_heads"):
        AprConfig(feature_dim=30, attention_heads=4)
    with pytest.raises(AprError, match="must not grow"):
        AprConfig(points=128, set_abstraction=((16, 1.0, 8, (8,)), (32, 1.0, 8, (8,))))
    with pytest.raises(AprError, match="positive"):
        AprConfig(set_abstraction=((16, -1.0, 8, (8,)),))
    with pytest.raises(AprError, match="one positive count per stage"):
        AprConfig(range_channels=(8, 16), range_blocks=(1,))
    with pytest.raises(Exception, match="unknown sensor profile"):
        AprConfig(sensor="hdl128")
    with pytest.raises(PoseModelError, match="points within 80 m"):
        prepare_inputs(np.full((5, 4), 200.0, np.float32), TINY)
    with pytest.raises(PoseModelError, match="with points"):
        prepare_inputs(np.zeros((0, 4), np.float32), TINY)


def _map(folder, count=6, x0=0.0):
    poses = np.stack([_pose(x0 + 2.0 * i, 0.5 * i, 0.1 * i) for i in range(count)])
    clouds = [_cloud(i) for i in range(count)]
    write_sequence(folder, clouds, poses, np.arange(count) * 0.1)
    return clouds, poses


def test_train_keeps_the_best_epoch_resumes_and_saves_load_attach(tmp_path):
    clouds, _ = _map(tmp_path / "map")
    _map(tmp_path / "val")
    config = TrainingConfig(epochs=2, batch_size=3, model=TINY, lti_offsets=(1.0,))
    cache = tmp_path / "cache"
    regressor = train_pose_model([tmp_path / "map"], tmp_path / "apr", config, tmp_path / "val", cache)
    history = regressor.info["history"]
    assert regressor.info["epochs"] == 2 and len(history) == 2 and np.isfinite(history[-1]["loss"])
    best = min(history, key=lambda row: row["validation"]["position_median_m"]
               + row["validation"]["orientation_median_deg"])
    assert regressor.info["best_epoch"] == best["epoch"]
    assert set(history[0]["step_seconds"]) == {"data", "forward", "backward"}
    assert (tmp_path / "apr" / PLOT).stat().st_size > 1000 and (tmp_path / "apr" / STATE).is_file()
    assert regressor.calibrated and regressor.info["confidence_fitted_on"]["frames"] == 6
    assert len(list(cache.glob("*.npz"))) == 2  # the map with its lateral views, and the validation session
    pose, confidence = regressor.predict(clouds[0])
    assert pose.shape == (4, 4) and np.allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
    assert 0.0 < confidence < 1.0
    loaded = load_pose_model(tmp_path / "apr")
    assert np.allclose(loaded.predict(clouds[0])[0], pose, atol=1e-5)
    assert loaded.normalisation == regressor.normalisation and loaded.confidence == regressor.confidence

    resumed = train_pose_model([tmp_path / "map"], tmp_path / "apr", TrainingConfig(
        epochs=3, batch_size=3, model=TINY, lti_offsets=(1.0,)), tmp_path / "val", cache)
    assert [row["epoch"] for row in resumed.info["history"]] == [1, 2, 3]
    assert resumed.info["history"][:2] == history  # the first two epochs were not run again
    with pytest.raises(PoseModelError, match="other training options"):
        train_pose_model([tmp_path / "map"], tmp_path / "apr", TrainingConfig(epochs=3, batch_size=4, model=TINY),
                         tmp_path / "val", cache)

    assert database_pose_model(tmp_path / "db") is None
    attach_to_database(tmp_path / "apr", tmp_path / "db")
    assert np.allclose(database_pose_model(tmp_path / "db").predict(clouds[0])[0],
                       load_pose_model(tmp_path / "apr").predict(clouds[0])[0], atol=1e-5)
    with pytest.raises(PoseModelError, match="not a pose-model checkpoint"):
        load_pose_model(tmp_path / "map")
    (tmp_path / "apr" / "apr.json").write_text("{}")
    with pytest.raises(PoseModelError, match="format"):
        load_pose_model(tmp_path / "apr")
    write_sequence(tmp_path / "no_poses", clouds[:2], None, None)
    with pytest.raises(AprError, match="has no poses"):
        train_pose_model([tmp_path / "no_poses"], tmp_path / "x", config, cache_dir=cache)


def test_a_randla_pose_model_trains_saves_and_loads(tmp_path):
    clouds, _ = _map(tmp_path / "map")
    _map(tmp_path / "val")
    train_pose_model([tmp_path / "map"], tmp_path / "pointnet", TrainingConfig(epochs=1, batch_size=3, model=TINY),
                     cache_dir=tmp_path / "cache")
    config = TrainingConfig(epochs=1, batch_size=3, model=TINY_RANDLA)
    regressor = train_pose_model([tmp_path / "map"], tmp_path / "apr", config, tmp_path / "val", tmp_path / "cache")
    assert np.isfinite(regressor.info["history"][0]["loss"])
    assert len(list((tmp_path / "cache").glob("map-*.npz"))) == 2  # the backbones' groups are cached apart
    loaded = load_pose_model(tmp_path / "apr")
    assert loaded.net.config.point_backbone == "randla" and loaded.net.config.randla_levels == ((8, 16, 4), (8, 32, 4))
    assert np.allclose(loaded.predict(clouds[0])[0], regressor.predict(clouds[0])[0], atol=1e-5)


def test_prepared_views_are_cached_and_lateral_views_move_the_pose(tmp_path):
    _, poses = _map(tmp_path / "map", 3)
    first = prepare_sequence(tmp_path / "map", TINY, (-1.0, 2.0), tmp_path / "cache")
    again = prepare_sequence(tmp_path / "map", TINY, (-1.0, 2.0), tmp_path / "cache")
    assert np.array_equal(first.points, again.points) and np.array_equal(first.centres[0], again.centres[0])
    assert first.frames.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2] and first.offsets.tolist()[:3] == [0.0, -1.0, 2.0]
    assert np.allclose((np.linalg.inv(poses[1]) @ first.poses[5])[:3, 3], [0.0, 2.0, 0.0])
    assert first.points.shape == (9, 128, 3) and len(first.range_cloud(4)) == 1000
    other = prepare_sequence(tmp_path / "map", TINY, (), tmp_path / "cache")
    assert len(other.points) == 3 and len(list((tmp_path / "cache").glob("*.npz"))) == 2


def test_the_place_encoders_descriptor_is_cached_and_enters_the_heads(tmp_path):
    _, poses = _map(tmp_path / "map", 4)
    config = AprConfig(**{**TINY_APR, "place_encoder": "bspr", "scene_coordinates": False})
    prepared = prepare_sequence(tmp_path / "map", config, (), tmp_path / "cache")
    assert prepared.places.shape == (4, 256) and np.allclose(np.linalg.norm(prepared.places, axis=1), 1.0, atol=1e-4)
    regressor = train_pose_model([tmp_path / "map"], tmp_path / "apr", TrainingConfig(
        epochs=1, batch_size=2, model=config, lti_offsets=(), place_warmup_steps=20), cache_dir=tmp_path / "cache")
    clouds = [open_sequence(tmp_path / "map").read(i).points for i in range(2)]
    poses = regressor.head_poses(clouds)
    assert set(poses) == {"point", "range", "fused"}
    net = regressor.net
    inputs = [prepare_inputs(c, config) for c in clouds]
    arguments = (torch.as_tensor(np.stack([i[0] for i in inputs])), torch.as_tensor(np.stack([i[1] for i in inputs])),
                 batch_groups([sample_groups(i[0], config) for i in inputs]))
    with torch.no_grad():
        one = net(*arguments, torch.as_tensor(prepared.places[:2]))["fused"]
        other = net(*arguments, torch.as_tensor(prepared.places[2:]))["fused"]
    assert not torch.allclose(one, other)  # the descriptor moves the answer
    meta = json.loads((tmp_path / "apr" / "apr.json").read_text())
    (tmp_path / "apr" / "apr.json").write_text(json.dumps({**meta, "place_encoder_hash": "0" * 64}))
    with pytest.raises(PoseModelError, match="another 'bspr' encoder"):
        load_pose_model(tmp_path / "apr")


def test_anchors_are_spread_along_the_trajectory_and_heads_answer_an_anchor_plus_an_offset():
    positions = np.column_stack([np.arange(0.0, 20.0, 1.0), np.zeros(20), np.zeros(20)])
    anchors = trajectory_anchors(np.vstack([positions, positions[::-1] + [0.5, 0.0, 0.0]]), 5.0)
    assert anchors[:, 0].tolist() == [0.0, 5.0, 10.0, 15.0]  # the way back adds none: it is within 5 m
    torch.manual_seed(0)
    net = AprNet(AprConfig(**{**TINY_APR, "anchors": 4, "scene_coordinates": False}))
    net.set_anchors(anchors / 20.0, 5.0 / 20.0)
    inputs = [prepare_inputs(_cloud(i), net.config) for i in range(4)]
    arguments = (torch.as_tensor(np.stack([i[0] for i in inputs])), torch.as_tensor(np.stack([i[1] for i in inputs])),
                 batch_groups([sample_groups(i[0], net.config) for i in inputs]))
    outputs = net(*arguments)
    best = outputs["fused_anchors"].argmax(dim=1)
    assert torch.allclose(outputs["fused"][:, :3], net.anchors[best] + outputs["fused_offset"] * 0.25)
    target = torch.zeros(4, 6)
    target[:, 0] = torch.tensor([0.0, 0.26, 0.5, 0.74])  # nearest anchors 0, 1, 2, 3
    assert net.nearest_anchor(target[:, :3]).tolist() == [0, 1, 2, 3]
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(80):
        loss = net.loss(net(*arguments), target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    net.eval()
    with torch.no_grad():
        assert net(*arguments)["fused_anchors"].argmax(dim=1).tolist() == [0, 1, 2, 3]  # learnt which is right
    with pytest.raises(AprError, match="cannot go with spatial_cells"):
        AprConfig(anchors=4, spatial_cells=4, yaw_bins=4)


def test_confidence_is_high_where_the_heads_agree_and_the_pose_is_right():
    rng = np.random.default_rng(0)
    truth = np.stack([_pose(x, 0.0, 0.0) for x in range(200)])
    good = rng.random(200) < 0.5
    spread = np.where(good, rng.uniform(0.0, 1.0, 200), rng.uniform(4.0, 20.0, 200))
    heads = {name: truth.copy() for name in ("point", "range", "fused")}
    heads["fused"][:, 0, 3] += np.where(good, 0.5, 8.0)
    heads["point"][:, 0, 3] = heads["fused"][:, 0, 3] + spread
    model, fitted = fit_confidence(heads, truth)
    assert fitted == {"frames": 200, "within": int(good.sum())}
    probability = model(head_spreads(heads))
    assert probability[good].min() > 0.9 and probability[~good].max() < 0.1
    same, _ = fit_confidence({name: truth for name in heads}, truth)  # every pose right: one class
    assert same.calibrated and same(np.zeros((1, 2)))[0] == pytest.approx(201 / 202)


def test_pose_model_refuses_a_scan_of_another_sensor(tmp_path):
    _map(tmp_path / "map", 4)
    regressor = train_pose_model([tmp_path / "map"], tmp_path / "apr", TrainingConfig(
        epochs=1, batch_size=2, model=TINY, lti_offsets=()), cache_dir=tmp_path / "cache")
    narrow = _cloud(9)
    narrow[:, 1] = np.abs(narrow[:, 0]) * np.tan(np.radians(30)) * np.sign(narrow[:, 1]) * 0.5
    narrow[:, 0] = np.abs(narrow[:, 0]) + 1.0
    with pytest.raises(PoseModelError, match="pose model's sensor \\(hdl64\\).*azimuth"):
        regressor.predict(narrow)


def test_train_pose_command(tmp_path):
    from typer.testing import CliRunner

    from lidarplace.clients.cli import app

    _map(tmp_path / "map", 4)
    sizes = {k: v for k, v in TINY.as_dict().items() if k != "sensor"}
    (tmp_path / "tiny.json").write_text(json.dumps({"model": sizes}))
    runner = CliRunner()
    common = ["train-pose", "--sequences", str(tmp_path / "map"), "--set", "epochs=1", "--set", "batch_size=2",
              "--method", "apr", "--config", str(tmp_path / "tiny.json"), "--cache", str(tmp_path / "cache")]
    result = runner.invoke(app, [*common, "--out", str(tmp_path / "apr")])
    assert result.exit_code == 0, result.output
    answer = json.loads(result.output.splitlines()[-1])
    assert answer["epochs"] == 1 and answer["sensor"] == "hdl64" and answer["method"] == "apr"  # sensor: from the
    # scans' elevations
    assert (tmp_path / "apr" / "model.safetensors").is_file()
    (tmp_path / "bad.json").write_text(json.dumps({"model": {"layers": 3}}))
    result = runner.invoke(app, [*common[:-4], "--out", str(tmp_path / "x"), "--config", str(tmp_path / "bad.json"),
                                 "--sensor", "hdl64"])
    assert result.exit_code == 2 and "expected fields of AprConfig" in result.output
    cube = np.random.default_rng(0).uniform(-30, 30, (2000, 4)).astype(np.float32)
    write_sequence(tmp_path / "cube", [cube] * 4, np.stack([_pose(i, 0, 0) for i in range(4)]), np.arange(4.0))
    result = runner.invoke(app, [*common[:1], "--sequences", str(tmp_path / "cube"), *common[3:], "--out",
                                 str(tmp_path / "y")])
    assert result.exit_code == 2 and "fit no sensor profile" in result.output and "--sensor NAME" in result.output


def test_rft_leaves_out_one_contiguous_run_of_each_trajectory():
    rng = np.random.default_rng(3)
    for _ in range(20):
        kept = rft_frames([40, 20], 0.1, rng)
        assert len(kept) == 60 - 4 - 2 and np.all(np.diff(kept) > 0)
        for start, length, cut in ((0, 40, 4), (40, 20, 2)):
            removed = sorted(set(range(start, start + length)) - set(kept.tolist()))
            assert len(removed) == cut and removed[-1] - removed[0] == cut - 1  # one run
    assert rft_frames([5, 3], 0.0, rng).tolist() == list(range(8))
    assert len(rft_frames([30], 0.01, rng)) == 29  # at least one frame goes
    with pytest.raises(AprError, match="rft_ratio"):
        train_pose_model(["unused"], "unused", TrainingConfig(rft_ratio=1.0))


def test_spatial_labels_are_the_grid_cell_and_the_yaw_bin():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    rotations = Rotation.from_euler("zyx", np.column_stack([yaw, rng.normal(0, 0.05, (50, 2))])).as_matrix()
    xy = rng.uniform(-1, 1, (50, 2))
    target = torch.as_tensor(np.column_stack([xy, np.zeros(50), log_quaternion(rotations)]), dtype=torch.float32)
    cell, yaw_bin = spatial_labels(target, 4, 8)
    assert cell.tolist() == (np.floor((xy[:, 0] + 1) * 2) * 4 + np.floor((xy[:, 1] + 1) * 2)).astype(int).tolist()
    expected = np.floor((yaw + np.pi) / (2 * np.pi) * 8).astype(int)
    assert np.mean(yaw_bin.numpy() == expected) > 0.9  # bins agree but for yaws within the tilt of an edge


def test_spatial_regularisation_heads_classify_and_gate():
    torch.manual_seed(1)
    config = AprConfig(**{**TINY.as_dict(), "spatial_cells": 3, "yaw_bins": 4})
    net = AprNet(config)
    inputs = [prepare_inputs(_cloud(i), config) for i in range(4)]
    points = torch.as_tensor(np.stack([i[0] for i in inputs]))
    images = torch.as_tensor(np.stack([i[1] for i in inputs]))
    groups = batch_groups([sample_groups(i[0], config) for i in inputs])
    outputs = net(points, images, groups)
    assert outputs["fused_position"].shape == (4, 9) and outputs["point_orientation"].shape == (4, 4)
    target = torch.randn(4, 6) * 0.5
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(15):
        loss = net.loss(net(points, images, groups), target)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert net.heads["fused"].position_gate.weight.grad is not None and losses[-1] < losses[0]
    with pytest.raises(AprError, match="both 0"):
        AprConfig(spatial_cells=4, yaw_bins=0)
