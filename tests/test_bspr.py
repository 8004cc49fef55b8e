import json
import shutil

import numpy as np
import pytest
import torch
from conftest import rotate_yaw

from lidarplace.models import learned
from lidarplace.models.bspr import BSPR, local_shape
from lidarplace.models.checkpoint import save_checkpoint
from lidarplace.models.encoder import EncoderError, available_encoders, encoder_from_identity, get_encoder
from lidarplace.models.layers import aligned_similarity, knn
from lidarplace.scans.io import read_scan
from lidarplace.scans.synthetic import simulate

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = {"dim": 32, "bev_width": 16, "point_width": 16, "clusters": 4, "voxel_width": 8, "heads": 2,
        "preprocess": {"points": 256, "max_voxels": 2048}}


@pytest.fixture(scope="module")
def kitti(real_data):
    return [read_scan(real_data / "kitti00" / f"{frame}.bin").points for frame in ("000094", "000198")]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    simulate("campus", 7, 1, 40, "os1-64", out, progress=False)
    return [read_scan(out / "00" / "velodyne" / f"{frame:06d}.bin").points for frame in (0, 39)]


@pytest.fixture(scope="module")
def encoder():
    return get_encoder("bspr", weights="random")


def test_registered_and_shapes(kitti):
    assert "bspr" in available_encoders()
    encoder = get_encoder("bspr", weights="random", **TINY)
    vectors = encoder.encode_batch(kitti)
    assert vectors.shape == (2, 32) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(encoder.encode(kitti[0]), vectors[0], atol=1e-5)  # batch = one by one


def test_same_seed_same_weights_and_identity(kitti):
    first, again = (get_encoder("bspr", weights="random", **TINY) for _ in range(2))
    np.testing.assert_array_equal(again.encode(kitti[0]), first.encode(kitti[0]))
    assert again.config_hash == first.config_hash
    assert get_encoder("bspr", weights="random", **{**TINY, "dim": 16}).config_hash != first.config_hash


@pytest.fixture(scope="module")
def bundled():
    return get_encoder("bspr")


@pytest.mark.parametrize("which", ["kitti", "simulated"])
def test_bev_descriptor_is_yaw_invariant(bundled, request, which):
    """With the bundled weights, random yaws move the BEV descriptor by under 0.03 cosine distance and under a
    tenth of the distance to another place (whole-sector yaws move it by nothing, see below; the polar and
    voxel grids only approximately follow the others)."""
    scan, other = request.getfixturevalue(which)
    reference = bundled.bev_descriptor(scan)
    to_other = 1.0 - reference @ bundled.bev_descriptor(other)
    for yaw in np.random.default_rng(5).uniform(-np.pi, np.pi, 4):
        moved = 1.0 - reference @ bundled.bev_descriptor(rotate_yaw(scan, yaw))
        assert moved < 0.03 and moved < 0.1 * to_other, (yaw, moved, to_other)


def test_bev_branch_is_exactly_invariant_to_rolled_sectors(encoder, kitti):
    image = torch.from_numpy(encoder.polar(encoder.prepare(kitti[0])))[None]
    with torch.inference_mode():
        tokens, match = encoder.network.bev(image)
        rolled_tokens, rolled_match = encoder.network.bev(torch.roll(image, 17, dims=3))
    torch.testing.assert_close(rolled_tokens, tokens, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(rolled_match, torch.roll(match, 17, dims=3), atol=1e-5, rtol=1e-4)


def test_bundled_sparse_and_fused_descriptors_tell_places_apart(bundled, kitti):
    """Version 2's sparse branch had collapsed: 2e-6 cosine distance between these two KITTI places. Now the
    sparse branch puts them more than 0.001 apart and the fused descriptor more than 0.01 (measured 0.0012
    and 0.057), and a 5 cm shift of the scan moves each by under 0.3 of that (measured 0.23 and 0.004)."""
    shifted = kitti[0].copy()
    shifted[:, :2] += 0.05
    batch = bundled.collate([bundled.network_inputs(bundled.prepare(scan), bundled.preprocess["seed"])
                             for scan in (*kitti, shifted)])
    with torch.inference_mode():
        output = bundled.network(batch)
    for name, vectors, floor in (("sparse", output["branches"][1], 0.001), ("fused", output["descriptor"], 0.01)):
        to_other, moved = float(1 - vectors[0] @ vectors[1]), float(1 - vectors[0] @ vectors[2])
        assert to_other > floor and moved < 0.3 * to_other, (name, to_other, moved)


@pytest.mark.parametrize("which", ["kitti", "simulated"])
def test_rerank_finds_the_yaw_and_prefers_the_same_place(encoder, request, which):
    scan, other = request.getfixturevalue(which)
    sector = 2 * np.pi / encoder.preprocess["sectors"]
    for yaw in np.random.default_rng(3).uniform(-np.pi, np.pi, 3):
        query, same, elsewhere = encoder.describe_batch([scan, rotate_yaw(scan, yaw), other])
        assert query.payload.dtype == np.float16 and query.payload.shape == (4, 16, 96)
        reranked = encoder.rerank(query.payload, np.stack([same.payload, elsewhere.payload]))
        assert reranked.distances[0] < 0.5 * reranked.distances[1], reranked.distances
        error = (reranked.yaws[0] - yaw + np.pi) % (2 * np.pi) - np.pi
        assert abs(error) <= sector, (np.degrees(yaw), np.degrees(reranked.yaws[0]))


def test_rerank_rejects_payloads_of_the_wrong_shape(encoder, kitti):
    payload = encoder.describe(kitti[0]).payload
    with pytest.raises(EncoderError, match="match map of shape"):
        encoder.rerank(payload[:, :8], payload[None])
    with pytest.raises(EncoderError, match="match map of shape"):
        encoder.rerank(payload, payload)


def _shape(cloud: np.ndarray) -> torch.Tensor:
    index, distance = knn(cloud, 12)
    return local_shape(torch.from_numpy(cloud)[None], torch.from_numpy(index)[None],
                       torch.from_numpy(distance)[None], radius=1.5)[0]


def test_local_shape_features_of_a_line_and_a_plane():
    line = np.zeros((64, 3), dtype=np.float32)
    line[:, 0] = np.linspace(0, 3, 64)
    linearity, planarity, scattering, _ = _shape(line).mean(0)
    assert linearity > 0.99 and scattering < 1e-3
    grid = np.stack(np.meshgrid(np.arange(16), np.arange(16)), -1).reshape(-1, 2) * 0.2
    plane = np.concatenate([grid, np.zeros((256, 1))], 1).astype(np.float32)
    linearity, planarity, scattering, verticality = _shape(plane).mean(0)
    assert planarity > linearity and scattering < 1e-3 and verticality < 1e-3
    wall = plane[:, [0, 2, 1]].copy()  # the same plane standing up: a horizontal normal
    assert _shape(wall)[:, 3].mean() > 0.99


def test_checkpoint_round_trip_and_identity(tmp_path, kitti):
    trained = get_encoder("bspr", weights="random", **TINY)
    with torch.no_grad():
        trained.network.project.bias.add_(0.5)
    save_checkpoint(tmp_path / "ckpt", "bspr", {"preprocess": trained.preprocess,
                                                "network": trained.config["network"]}, trained.network.state_dict())
    loaded = get_encoder("bspr", checkpoint=tmp_path / "ckpt")
    np.testing.assert_allclose(loaded.encode(kitti[0]), trained.encode(kitti[0]), atol=1e-6)
    assert loaded.checkpoint == (tmp_path / "ckpt" / "model.safetensors").read_bytes()
    assert loaded.config_hash != trained.config_hash
    with pytest.raises(EncoderError, match="logpr"):
        get_encoder("logpr", checkpoint=tmp_path / "ckpt")
    with pytest.raises(EncoderError, match="cannot change a trained"):
        get_encoder("bspr", checkpoint=tmp_path / "ckpt", dim=64)
    (tmp_path / "ckpt" / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(EncoderError, match="unreadable safetensors"):
        get_encoder("bspr", checkpoint=tmp_path / "ckpt")
    (tmp_path / "ckpt" / "config.json").write_text(json.dumps({"weights": 1}))
    with pytest.raises(EncoderError, match="not a checkpoint config"):
        get_encoder("bspr", checkpoint=tmp_path / "ckpt")


def test_no_silent_untrained_model(tmp_path, monkeypatch):
    monkeypatch.setattr(learned, "BUNDLED", tmp_path)
    with pytest.raises(EncoderError, match="no bundled weights.*weights='random'"):
        get_encoder("bspr")
    with pytest.raises(EncoderError, match="no checkpoint folder"):
        get_encoder("bspr", checkpoint=tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(EncoderError, match="model.safetensors and config.json missing"):
        get_encoder("bspr", checkpoint=tmp_path / "empty")


@pytest.mark.parametrize("options, message", [
    ({"weights": "trained"}, "weights must be 'random' or 'bundled'"),
    ({"weights": "random", "width": 3}, "unknown bspr option"),
    ({"weights": "random", "preprocess": {"budget": 3}}, "unknown preprocess option"),
])
def test_bad_options(options, message):
    with pytest.raises(EncoderError, match=message):
        get_encoder("bspr", **options)


@pytest.mark.parametrize("points, message", [
    (np.zeros((10, 2), dtype=np.float32), "shape"),
    (np.full((10, 3), np.nan, dtype=np.float32), "no finite points"),
    (np.full((10, 3), 500.0, dtype=np.float32), "no points between"),
    (np.array([["a", "b", "c"]]), "numeric"),
])
def test_bad_scans(points, message):
    with pytest.raises(EncoderError, match=message):
        get_encoder("bspr", weights="random", **TINY).encode(points)


def test_preprocessing_budget(kitti):
    encoder = BSPR(weights="random", **TINY)
    cloud = encoder.prepare(kitti[0])
    assert cloud.shape[1] == 3 and len(cloud) <= 2048
    assert np.sqrt((cloud ** 2).sum(1)).max() <= encoder.preprocess["max_range"] + 1e-3
    inputs = encoder.network_inputs(cloud, 0)
    assert inputs["points"].shape == (256, 3) and inputs["polar"].shape == (2, 32, 96)
    assert inputs["neighbours"].shape == (256, 12) and (inputs["neighbours"][:, 0] == np.arange(256)).all()


def test_a_database_identity_rebuilds_the_bundled_encoder(bundled):
    """Databases built outside the service (`lidarplace build`, the demo) record only the identity."""
    assert encoder_from_identity(bundled.identity).config_hash == bundled.config_hash
    with pytest.raises(EncoderError, match="config hash 000000000000"):
        encoder_from_identity(bundled.identity | {"config_hash": "0" * 64})


# --- a field of view short of 360 degrees (fov_deg) ------------------------------------------------------------


def ahead(scan: np.ndarray, half_angle: float = 35.2) -> np.ndarray:
    """The points of a spinning scan that a forward-looking sensor of 70.4 degrees would see."""
    return scan[np.abs(np.degrees(np.arctan2(scan[:, 1], scan[:, 0]))) <= half_angle]


def test_shifts_across_a_field_of_view_do_not_wrap_around():
    rng = np.random.default_rng(0)
    query = torch.from_numpy(rng.random((4, 16, 96)).astype(np.float32))
    shifted = torch.zeros_like(query)
    shifted[..., 10:] = query[..., :-10]  # candidate column k + 10 holds query column k; 10 fall out of view
    similarity, shift = aligned_similarity(query, shifted[None], periodic=False)
    assert int(shift[0]) == 10
    assert float(similarity[0]) < 1.0 - 1e-3  # the columns shifted out count as unmatched
    rolled = torch.roll(query, 30, dims=-1)
    _, circular = aligned_similarity(query, rolled[None])
    assert int(circular[0]) == 30
    far = torch.zeros_like(query)
    far[..., 60:] = query[..., :36]  # 60 columns: beyond half the view, not tried, so no shift aligns it
    far_similarity, _ = aligned_similarity(query, far[None], periodic=False)
    wrapped, _ = aligned_similarity(query, far[None])  # around the circle the 60-column shift is tried
    assert float(far_similarity[0]) < float(wrapped[0]) - 0.05


def test_a_field_of_view_changes_the_grid_the_convolutions_and_the_identity(bundled, kitti):
    narrow = get_encoder("bspr", fov_deg=70.4)
    assert narrow.preprocess["fov_deg"] == 70.4 and narrow.config_hash != bundled.config_hash
    assert not any(layer.periodic for layer in narrow.network.bev.cnn)
    assert all(layer.periodic for layer in bundled.network.bev.cnn)
    assert get_encoder("bspr", fov_deg=360).config_hash == bundled.config_hash  # 360 is left out of the config
    inputs = narrow.network_inputs(narrow.prepare(kitti[0]), 0)
    azimuth = np.degrees(np.arctan2(inputs["points"][:, 1], inputs["points"][:, 0]))
    assert np.abs(azimuth).max() <= 35.2 + 1e-3  # the sparse branch sees only the view too
    assert (inputs["polar"][0] > 0).mean(axis=0).min() > 0  # every sector of the view holds points
    assert encoder_from_identity(narrow.identity).config_hash == narrow.config_hash


def test_fewer_points_are_the_checkpoint_with_that_config_and_a_database_identity_of_their_own(bundled, kitti,
                                                                                               tmp_path):
    fewer = get_encoder("bspr", points=512)
    assert fewer.preprocess["points"] == 512 and fewer.config_hash != bundled.config_hash
    assert len(fewer.network_inputs(fewer.prepare(kitti[0]), 0)["points"]) == 512
    folder = shutil.copytree(learned.BUNDLED / "bspr", tmp_path / "bspr-512")
    config = json.loads((folder / "config.json").read_text())
    config["config"]["preprocess"]["points"] = 512
    (folder / "config.json").write_text(json.dumps(config))
    edited = get_encoder("bspr", checkpoint=folder)
    ours, theirs = fewer.describe(kitti[0]), edited.describe(kitti[0])
    assert np.array_equal(ours.vector, theirs.vector) and np.array_equal(ours.payload, theirs.payload)
    assert encoder_from_identity(fewer.identity).config_hash == fewer.config_hash
    assert not np.allclose(ours.vector, bundled.describe(kitti[0]).vector)


def test_rerank_across_a_field_of_view_finds_the_yaw(kitti):
    narrow = get_encoder("bspr", fov_deg=70.4)
    scan, other = kitti
    sector = 70.4 / narrow.preprocess["sectors"]
    for yaw_deg in (-12.0, 0.0, 9.0):
        # what the sensor sees after turning by yaw: the spinning scan rotated, then cut to the view
        query, same, elsewhere = narrow.describe_batch([ahead(scan), ahead(rotate_yaw(scan, np.radians(yaw_deg))),
                                                        ahead(other)])
        reranked = narrow.rerank(query.payload, np.stack([same.payload, elsewhere.payload]))
        assert reranked.distances[0] < reranked.distances[1], reranked.distances
        assert abs(np.degrees(reranked.yaws[0]) - yaw_deg) <= 2 * sector, (yaw_deg, np.degrees(reranked.yaws[0]))


@pytest.mark.parametrize("options, message", [
    ({"fov_deg": 0}, r"fov_deg must be a number of degrees of azimuth in \(0, 360\], got 0"),
    ({"fov_deg": "wide"}, "fov_deg must be a number"),
    ({"neighbours": 8}, "options neighbours cannot change a trained bspr checkpoint.*it takes fov_deg, points"),
    ({"points": 8}, "points must be a whole number of sampled points, at least the 12 neighbours of each, got 8"),
    ({"points": 512.0}, "points must be a whole number"),
    ({"points": True}, "points must be a whole number"),
])
def test_bad_view_options(options, message):
    with pytest.raises(EncoderError, match=message):
        get_encoder("bspr", **options)


def test_a_scan_with_nothing_in_view_is_refused(kitti):
    behind = kitti[0][kitti[0][:, 0] < -5]
    with pytest.raises(EncoderError, match="within its 70.4 degree field of view ahead"):
        get_encoder("bspr", weights="random", fov_deg=70.4, **TINY).describe(behind)
