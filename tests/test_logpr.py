import numpy as np
import pytest
import torch
from conftest import rotate_yaw

from lidarplace.models.checkpoint import save_checkpoint
from lidarplace.models.encoder import EncoderError, get_encoder
from lidarplace.scans.io import read_scan

pytestmark = pytest.mark.usefixtures("one_torch_thread")

TINY = {"dim": 32, "width": 16, "layers": 1, "heads": 2, "voxel_width": 8, "image_width": 8,
        "image_size": [64, 192], "preprocess": {"points": 256, "max_voxels": 2048}}


@pytest.fixture(scope="module")
def scans(real_data):
    return [read_scan(real_data / "kitti00" / f"{frame}.bin").points for frame in ("000094", "000198")]


def test_lidar_only(scans):
    encoder = get_encoder("logpr", weights="random", **TINY)
    vectors = encoder.encode_batch(scans)
    assert vectors.shape == (2, 32) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, rtol=1e-5)
    assert not np.allclose(vectors[0], vectors[1])
    with pytest.raises(EncoderError, match="no camera branch"):
        encoder.describe_with_images(scans[:1], [np.zeros((40, 120, 3), dtype=np.uint8)])


def test_camera_branch_fuses_the_image(scans):
    encoder = get_encoder("logpr", weights="random", **{**TINY, "camera": True})
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (90, 300, 3), dtype=np.uint8) for _ in scans]
    fused = np.stack([d.vector for d in encoder.describe_with_images(scans, images)])
    assert fused.shape == (2, 32)
    np.testing.assert_allclose(np.linalg.norm(fused, axis=1), 1.0, rtol=1e-5)
    other_image = encoder.describe_with_images(scans[:1], [255 - images[0]])[0].vector
    assert not np.allclose(other_image, fused[0], atol=1e-4)  # the image changes the fused descriptor
    lidar_only = encoder.encode(scans[0])  # no image: the LiDAR descriptor
    assert lidar_only.shape == (32,) and not np.allclose(lidar_only, fused[0], atol=1e-4)
    with pytest.raises(EncoderError, match="2 scans but 1 images"):
        encoder.describe_with_images(scans, images[:1])
    with pytest.raises(EncoderError, match=r"shape \(H, W, 3\)"):
        encoder.describe_with_images(scans[:1], [np.zeros((10, 10))])


def test_default_size_and_bad_options(scans):
    encoder = get_encoder("logpr", weights="random")
    assert encoder.dim == 256 and encoder.preprocess["points"] == 1024
    with pytest.raises(EncoderError, match="unknown logpr option"):
        get_encoder("logpr", weights="random", clusters=3)
    for sectors in (-2, 127, 1.5):
        with pytest.raises(EncoderError, match="even number of azimuth sectors"):
            get_encoder("logpr", weights="random", sectors=sectors)


def test_weights_of_another_version_are_refused(tmp_path):
    """A checkpoint of version 1 (no norm on the pooled features) must fail with a clear error."""
    encoder = get_encoder("logpr", weights="random", **TINY)
    state = {key: value for key, value in encoder.network.state_dict().items() if not key.startswith("pooled_norm")}
    save_checkpoint(tmp_path / "v1", "logpr", {"preprocess": encoder.preprocess,
                                               "network": encoder.config["network"]}, state)
    with pytest.raises(EncoderError, match=r"do not fit the network of logpr version 5 \(Missing key.*pooled_norm"):
        get_encoder("logpr", checkpoint=tmp_path / "v1")
    # version 4 had no `whole_cloud`
    network = {key: value for key, value in encoder.config["network"].items() if key != "whole_cloud"}
    save_checkpoint(tmp_path / "v4", "logpr", {"preprocess": encoder.preprocess, "network": network},
                    encoder.network.state_dict())
    with pytest.raises(EncoderError,
                       match=r"v4: its network config does not fit logpr version 5 \(it lacks whole_cloud\)"):
        get_encoder("logpr", checkpoint=tmp_path / "v4")


def test_the_sparse_unet_sees_the_whole_prepared_cloud(scans):
    """Version 5: the voxel features come from every prepared point, not only the sampled ones (which are
    among them); `whole_cloud=False` is version 4's U-Net over the sampled points."""
    torch.manual_seed(0)
    encoder = get_encoder("logpr", weights="random", **TINY)
    prepared = encoder.prepare(scans[0])
    sample = encoder.network_inputs(prepared, 0)
    assert sample["points"].shape == (256, 3) and sample["cloud"].shape == (2048, 3)

    def descriptor(sample):
        with torch.inference_mode():
            return encoder.network({key: torch.from_numpy(value)[None] for key, value in sample.items()})["descriptor"]

    sampled_only = {"points": sample["points"], "cloud": sample["points"]}  # version 4's U-Net input
    assert not torch.allclose(descriptor(sample), descriptor(sampled_only), atol=1e-4)
    v4 = get_encoder("logpr", weights="random", **{**TINY, "whole_cloud": False})
    assert set(v4.network_inputs(prepared, 0)) == {"points"}


def test_point_features_see_range_as_well_as_direction():
    """A LayerNorm after a linear map of raw xyz keeps only a point's direction (version 2's point branch)."""
    torch.manual_seed(0)
    network = get_encoder("logpr", weights="random").network
    directions = torch.nn.functional.normalize(torch.randn(500, 3) * torch.tensor([1.0, 1.0, 0.1]), dim=1)
    features = [network.point_features(directions * radius) for radius in (20.0, 30.0)]
    same_direction = torch.nn.functional.cosine_similarity(*features).mean()
    assert same_direction < 0.8


@pytest.mark.parametrize("sectors", [128, 0])
def test_cylindrical_grid_makes_the_descriptor_yaw_invariant(scans, sectors):
    """With azimuth sectors a yaw of an even number of sectors leaves the descriptor as it is (the sparse
    convolution wraps around the azimuth; its stride-2 level groups sectors in pairs); on the Cartesian grid
    (sectors=0) it moves it more than another scan does."""
    torch.manual_seed(0)
    encoder = get_encoder("logpr", weights="random", sectors=sectors)
    inputs = [encoder.network_inputs(encoder.prepare(scan), 0) for scan in scans]
    assert set(inputs[0]) == {"points", "cloud"} and inputs[0]["cloud"].shape == (8192, 3)

    def descriptor(sample, yaw=0.0):
        with torch.inference_mode():
            batch = {key: torch.from_numpy(rotate_yaw(value, yaw))[None] for key, value in sample.items()}
            return encoder.network(batch)["descriptor"][0]

    reference, other = (descriptor(sample) for sample in inputs)
    moved = [1 - float(reference @ descriptor(inputs[0], 2 * np.pi * k / 128)) for k in (2, 38, 64)]
    to_other = 1 - float(reference @ other)
    if sectors:
        assert max(moved) < 0.0001 * to_other, (moved, to_other)
    else:
        assert max(moved) > to_other


def test_bundled_descriptor_does_not_hang_on_which_points_are_drawn(scans):
    """Farthest-point sampling: a 5 cm shift of a scan moves the bundled descriptor by under 0.3 of the
    distance to another place (measured 0.16 with version 5's weights, 0.15 with version 4's; version 4's
    with points drawn at random, 1.22)."""
    encoder = get_encoder("logpr")
    reference, other = (encoder.encode(scan) for scan in scans)
    shifted = scans[0].copy()
    shifted[:, :2] += 0.05
    assert 1 - reference @ encoder.encode(shifted) < 0.3 * (1 - reference @ other)
