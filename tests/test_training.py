import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lidarplace.clients.cli import app
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.synthetic import simulate
from lidarplace.training.augment import Augmentation
from lidarplace.training.data import FrameSet, load_frames
from lidarplace.training.loop import PairSampler, TrainConfig, pair_masks, train, validation_recalls
from lidarplace.training.losses import LOSSES, batch_hard_triplet, multi_similarity, ordered_triplets

pytestmark = pytest.mark.usefixtures("one_torch_thread")

NETWORK = {"dim": 32, "bev_width": 16, "point_width": 16, "clusters": 4, "voxel_width": 8, "heads": 2}
PREPROCESS = {"points": 256, "max_voxels": 2048}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("world")
    simulate("urban", 3, 2, 40, "vlp16", out, progress=False)
    return out


@pytest.fixture(scope="module")
def second_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("second_world")
    simulate("forest", 4, 1, 40, "vlp16", out, progress=False)
    return out


@pytest.fixture(scope="module")
def encoder():
    return get_encoder("bspr", weights="random", preprocess=PREPROCESS, **NETWORK)


@pytest.fixture(scope="module")
def frames(world, encoder):
    return load_frames([world], encoder, progress=False)


def test_frames_and_cache(world, encoder, frames, tmp_path):
    assert len(frames) == 80 and frames.session_names == [f"{world.name}/00", f"{world.name}/01"]
    assert (frames.world == 0).all() and list(np.unique(frames.session)) == [0, 1]
    cached = load_frames([world], encoder, tmp_path, progress=False)
    again = load_frames([world], encoder, tmp_path, progress=False)  # read back from the cache
    assert len(list(tmp_path.glob("*.npz"))) == 2
    for a, b, c in zip(frames.clouds, cached.clouds, again.clouds, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)


def test_validation_of_one_drive_scores_only_the_queries_after_its_split(frames, encoder):
    # One drive that passes ten places twice, 100 s apart; its first five returns carry the scans of other places.
    first = list(range(10))
    clouds = [frames.clouds[i] for i in first] + [frames.clouds[i + 20] for i in range(5)] \
        + [frames.clouds[i] for i in range(5, 10)]
    poses = np.concatenate([frames.poses[first], frames.poses[first]])
    drive = FrameSet(clouds, poses[:, :3, 3].copy(), poses, np.r_[np.arange(10.0), 100 + np.arange(10.0)],
                     np.zeros(20, int), np.zeros(20, int), ["drive"])
    everything = validation_recalls(encoder, drive, "pnv")["recall_at_1"]
    after_split = validation_recalls(encoder, drive, "pnv", queries_from=105)["recall_at_1"]
    assert after_split == 1.0 and everything < 1.0


def test_pair_masks_and_sampler(frames):
    index = np.array([0, 1, 30, 0])
    positive, negative = pair_masks(frames, index, 3.0, 20.0)
    distance = np.linalg.norm(frames.positions[index][:, None] - frames.positions[index][None], axis=2)
    np.testing.assert_array_equal(positive, (distance < 3.0) & (index[:, None] != index[None]))
    np.testing.assert_array_equal(negative, distance > 20.0)
    assert not positive[0, 3] and not negative[0, 3]  # the same frame twice is neither
    sampler = PairSampler(frames, 3.0, 30.0)
    batch = sampler.batch(8, np.random.default_rng(0))
    anchors, partners = batch[:4], batch[4:]
    assert (np.linalg.norm(frames.positions[anchors] - frames.positions[partners], axis=1) < 3.0).all()
    for anchor, partner in zip(anchors, partners, strict=True):
        if len(sampler.revisits[anchor]):  # a revisit is preferred when there is one
            assert partner in sampler.revisits[anchor]


def test_sampler_pairs_anchors_with_nearby_negatives(frames):
    sampler = PairSampler(frames, 3.0, 30.0, negative_radius=6.0)
    for seed in range(5):
        anchors = sampler.batch(16, np.random.default_rng(seed))[:8]
        gaps = np.linalg.norm(frames.positions[anchors[:4]] - frames.positions[anchors[4:]], axis=1)
        assert ((gaps > 6.0) & (gaps <= 12.0)).all(), gaps
        assert (frames.world[anchors[:4]] == frames.world[anchors[4:]]).all()
    random_batches = [PairSampler(frames, 3.0, 30.0).batch(16, np.random.default_rng(s))[:8] for s in range(5)]
    assert any((np.linalg.norm(frames.positions[b[:4]] - frames.positions[b[4:]], axis=1) > 12.0).any()
               for b in random_batches)


def test_one_world_batches_keep_each_batch_in_one_world(world, second_world, encoder):
    frames = load_frames([world, second_world], encoder, progress=False)
    worlds_of = [np.unique(frames.world[PairSampler(frames, 3.0, 30.0, negative_radius=6.0, one_world=True)
                                        .batch(16, np.random.default_rng(seed))]) for seed in range(10)]
    assert all(len(found) == 1 for found in worlds_of)
    assert {int(found[0]) for found in worlds_of} == {0, 1}  # every world gets batches
    mixed = [np.unique(frames.world[PairSampler(frames, 3.0, 30.0, negative_radius=6.0)
                                    .batch(16, np.random.default_rng(seed))]) for seed in range(10)]
    assert any(len(found) == 2 for found in mixed)


def test_balanced_worlds_draw_a_small_world_as_often_as_a_large_one(world, second_world, encoder):
    frames = load_frames([world, second_world], encoder, progress=False)  # 80 and 40 frames

    def share_of_second(balanced: bool) -> float:
        sampler = PairSampler(frames, 3.0, 30.0, one_world=True, balanced_worlds=balanced)
        rng = np.random.default_rng(0)
        return float(np.mean([frames.world[sampler.batch(8, rng)[0]] == 1 for _ in range(600)]))

    assert share_of_second(False) == pytest.approx(1 / 3, abs=0.06)
    assert share_of_second(True) == pytest.approx(1 / 2, abs=0.06)


def test_losses_by_hand():
    descriptors = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.8, 0.6], [0.0, 1.0]]), dim=1)
    positive = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.bool)
    negative = torch.tensor([[0, 0, 1], [0, 0, 1], [1, 1, 0]], dtype=torch.bool)
    # anchor 0: d(0,1) = sqrt(0.4), d(0,2) = sqrt(2); anchor 1: d(1,0) = sqrt(0.4), d(1,2) = sqrt(0.8)
    expected = (max(0.4 ** 0.5 - 2 ** 0.5 + 1.0, 0) + max(0.4 ** 0.5 - 0.8 ** 0.5 + 1.0, 0)) / 2
    assert float(batch_hard_triplet(descriptors, positive, negative, margin=1.0)) == pytest.approx(expected, 1e-5)
    assert float(batch_hard_triplet(descriptors, positive, negative, margin=0.1)) == pytest.approx(0.0, abs=1e-6)
    assert float(multi_similarity(descriptors, positive, negative)) == 0.0  # mining drops easy pairs
    assert float(multi_similarity(descriptors, torch.zeros(3, 3, dtype=torch.bool), negative)) == 0.0
    hard = torch.tensor([[1.0, 0.0], [0.6, 0.8], [0.8, 0.6]])  # each anchor's negative is closer than its positive
    # anchor 0: positive similarity 0.6, negative 0.8; anchor 1: positive 0.6, negative 0.96
    expected = np.mean([np.log1p(np.exp(-2 * (0.6 - 0.5))) / 2 + np.log1p(np.exp(50 * (n - 0.5))) / 50
                        for n in (0.8, 0.96)])
    assert float(multi_similarity(hard, positive, negative)) == pytest.approx(expected, rel=1e-5)


def test_ordered_triplets_by_hand():
    metres = torch.cdist(*[torch.tensor([[0.0], [5.0], [30.0]])] * 2)  # three frames along a road
    distance = torch.tensor([[0.0, 0.5, 0.3], [0.5, 0.0, 0.9], [0.3, 0.9, 0.0]])
    one_world = torch.ones(3, 3, dtype=torch.bool)
    # within 25 m and 10 m nearer than another frame: (0, 1, 2) hinges at 0.5 - 0.3 + 0.1, (1, 0, 2) is satisfied
    loss = ordered_triplets(distance, metres, one_world, radius=25.0, gap=10.0, margin=0.1)
    assert float(loss) == pytest.approx(0.15)
    two_worlds = torch.tensor([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=torch.bool)  # the far frame elsewhere
    assert float(ordered_triplets(distance, metres, two_worlds, radius=25.0, gap=10.0, margin=0.1)) == 0.0
    assert float(ordered_triplets(distance, metres, one_world, radius=25.0, gap=30.0, margin=0.1)) == 0.0


@pytest.mark.parametrize("loss", sorted(LOSSES))
def test_a_few_steps_lower_the_loss(frames, loss):
    encoder = get_encoder("bspr", weights="random", preprocess=PREPROCESS, **NETWORK)
    index = PairSampler(frames, 3.0, 30.0).batch(16, np.random.default_rng(1))
    positive, negative = (torch.from_numpy(m) for m in pair_masks(frames, index, 3.0, 20.0))
    batch = encoder.collate([encoder.network_inputs(frames.clouds[i], 0) for i in index])
    optimizer = torch.optim.Adam(encoder.network.parameters(), lr=1e-3)
    encoder.network.train()
    values = []
    for _ in range(8):
        value = LOSSES[loss](encoder.network(batch)["descriptor"], positive, negative)
        optimizer.zero_grad()
        value.backward()
        optimizer.step()
        values.append(float(value.detach()))
    assert values[-1] < 0.8 * values[0], values


def test_augmentation():
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-20, 20, (1000, 3)).astype(np.float32)
    out = Augmentation(translation=0.0, jitter=0.0, dropout=0.0, flip=0.0)(cloud, np.random.default_rng(1))
    np.testing.assert_allclose(np.hypot(out[:, 0], out[:, 1]), np.hypot(cloud[:, 0], cloud[:, 1]), rtol=1e-5)
    np.testing.assert_array_equal(out[:, 2], cloud[:, 2])
    assert not np.allclose(out[:, :2], cloud[:, :2])
    dropped = Augmentation(yaw=False, translation=0.0, jitter=0.0, dropout=0.5, flip=0.0)(cloud, rng)
    assert 500 <= len(dropped) < 1000
    first, second = (Augmentation()(cloud, np.random.default_rng(3)) for _ in range(2))
    np.testing.assert_array_equal(first, second)


def _config(world, out, epochs, **changes):
    return TrainConfig(encoder="bspr", sequences=[world], out=out, epochs=epochs, steps_per_epoch=2, batch_size=4,
                       network=NETWORK, preprocess=PREPROCESS, progress=False, **changes)


@pytest.mark.parametrize("average_decay", [0.0, 0.5])
def test_train_checkpoint_resume(world, tmp_path, average_decay):
    straight = train(_config(world, tmp_path / "straight", 2, average_decay=average_decay), log=lambda line: None)
    train(_config(world, tmp_path / "split", 1, average_decay=average_decay), log=lambda line: None)
    resumed = train(_config(world, tmp_path / "split", 2, average_decay=average_decay), log=lambda line: None)
    assert [e["epoch"] for e in resumed["history"]] == [1, 2]
    for a, b in zip(straight["history"], resumed["history"], strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-4) and a["recall_at_1"] == pytest.approx(b["recall_at_1"])
    for name, value in get_encoder("bspr", checkpoint=tmp_path / "straight").network.state_dict().items():
        torch.testing.assert_close(get_encoder("bspr", checkpoint=tmp_path / "split").network.state_dict()[name],
                                   value, rtol=1e-4, atol=1e-5)
    if average_decay:  # the checkpoint holds the average, the training state the live weights it goes on from
        live = torch.load(tmp_path / "split" / "train_state.pt", weights_only=False)["network"]
        saved = get_encoder("bspr", checkpoint=tmp_path / "split").network.state_dict()
        assert any(not torch.allclose(live[name], saved[name]) for name in saved)
    loaded = get_encoder("bspr", checkpoint=tmp_path / "split")
    assert loaded.dim == 32 and (tmp_path / "split" / "best" / "model.safetensors").is_file()
    assert (tmp_path / "split" / "training.png").stat().st_size > 1000
    history = json.loads((tmp_path / "split" / "history.json").read_text())
    assert len(history) == 2 and 0.0 <= history[-1]["recall_at_1"] <= 1.0
    stored = json.loads((tmp_path / "split" / "config.json").read_text())
    assert stored["encoder"] == "bspr" and stored["training"]["config"]["loss"] == "triplet"


@pytest.mark.parametrize("weight", ["coarse_weight", "ordered_weight"])
def test_coarse_and_ordered_losses_add_to_the_first_step(world, tmp_path, weight):
    def first_loss(value: float) -> float:
        config = _config(world, tmp_path / f"{weight}{value}", 1, coarse_weight=0.0, ordered_weight=0.0,
                         coarse_positive_radius=10.0, coarse_negative_radius=20.0)  # the 40 m sessions
        config = config.model_copy(update={"steps_per_epoch": 1, "batch_size": 16, weight: value})
        return train(config, log=lambda line: None)["history"][0]["loss"]

    assert first_loss(1.0) > first_loss(0.0) + 1e-3


def test_cli_train_and_bad_options(world, tmp_path):
    runner = CliRunner()
    common = ["train", "--encoder", "logpr", "--sequences", str(world), "--out", str(tmp_path / "ckpt"),
              "--set", "epochs=1", "--set", "steps_per_epoch=1", "--set", "batch_size=4",
              "--set", "preprocess.points=128", "--set", "network.width=16", "--set", "network.dim=16"]
    result = runner.invoke(app, common)
    assert result.exit_code == 0, result.output
    assert get_encoder("logpr", checkpoint=tmp_path / "ckpt").dim == 16
    for extra, message in ((["--set", "loss=contrastive"], "loss"),
                           (["--set", "negative_radius=1"], "below the positive"),
                           (["--set", "coarse_negative_radius=10"], "below the coarse-positive radius 25"),
                           (["--set", "network.clusters=2"], "unknown logpr option"),
                           (["--init", str(tmp_path / "ckpt"), "--set", "preprocess.points=64"],
                            "cannot change a trained logpr checkpoint")):
        bad = runner.invoke(app, common[:-6] + ["--out", str(tmp_path / "bad")] + extra)
        assert bad.exit_code == 2 and message in bad.output, bad.output
    missing = runner.invoke(app, ["train", "--encoder", "bspr", "--sequences", str(tmp_path / "nowhere"),
                                  "--out", str(tmp_path / "x")])
    assert missing.exit_code == 2 and "not a folder" in missing.output


def test_a_checkpoint_fine_tunes_for_a_narrow_field_of_view(world, tmp_path):
    """--init with the view option fov_deg: the network's polar grid and match maps span the view, the saved
    weights keep it, and random yaws and flips (which would turn the view away from the points) are off."""
    train(_config(world, tmp_path / "wide", 1), log=lambda line: None)
    lines = []
    config = _config(world, tmp_path / "narrow", 1).model_copy(
        update={"init": tmp_path / "wide", "network": {}, "preprocess": {"fov_deg": 70.4}})
    result = train(config, log=lines.append)
    assert any("70.4 degree field of view: no random yaw or flips" in line for line in lines), lines
    assert np.isfinite(result["history"][0]["loss"])
    narrow = get_encoder("bspr", checkpoint=tmp_path / "narrow")
    assert narrow.preprocess["fov_deg"] == 70.4 and not any(layer.periodic for layer in narrow.network.bev.cnn)
    assert "fov_deg" not in get_encoder("bspr", checkpoint=tmp_path / "wide").preprocess
