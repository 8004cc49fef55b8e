
import numpy as np
import pytest
from conftest import DATA as REAL
from conftest import rotate_yaw

from lidarplace.models.encoder import EncoderError, available_encoders, get_encoder, register_encoder
from lidarplace.models.scancontext import ScanContext

KITTI_OTHERS = ["kitti08_pair/001500.bin"] + [f"kitti00/{frame:06d}.bin" for frame in (94, 95, 198, 199)]


def read_kitti(relative: str) -> np.ndarray:
    from lidarplace.scans.io import read_scan

    return read_scan(REAL / relative).points


@pytest.fixture(scope="module")
def encoder() -> ScanContext:
    return get_encoder("scancontext")


@pytest.fixture(scope="module")
def structured_scene() -> np.ndarray:
    """A ring of walls of varying heights: asymmetric in azimuth, so every shift is distinguishable."""
    rng = np.random.default_rng(0)
    azimuth = rng.uniform(0, 2 * np.pi, 40_000)
    distance = rng.uniform(3, 70, azimuth.size)
    height = 3 * np.sin(3 * azimuth) + 2 * np.cos(azimuth) + distance / 20
    return np.column_stack([distance * np.cos(azimuth), distance * np.sin(azimuth), height]).astype(np.float32)


def test_bins_follow_the_reference_quantisation(encoder):
    h = encoder.mounting_height
    points = np.array(
        [
            [1.0, 0.0, 0.5],  # ring 1 (r in (0, 4]), azimuth 0 -> sector 1 (clamped from ceil(0) = 0)
            [1.0, 0.0, -0.2],  # same bin, lower: the max wins
            [0.0, 10.0, 1.0],  # r 10 -> ceil(2.5) = ring 3; azimuth 90 -> ceil(15) = sector 15
            [0.0, -10.0, -3.0],  # azimuth 270 -> sector 45; z + h stays negative and is kept
            [90.0, 0.0, 5.0],  # beyond 80 m: dropped
        ],
        dtype=np.float32,
    )
    context = encoder.context(points)
    expected = np.zeros((20, 60), dtype=np.float32)
    expected[0, 0] = 0.5 + h
    expected[2, 14] = 1.0 + h
    expected[2, 44] = -3.0 + h
    np.testing.assert_allclose(context, expected, rtol=1e-6)


def test_vector_is_the_normalised_ring_key(encoder, structured_scene):
    description = encoder.describe(structured_scene)
    ring_key = description.payload.mean(axis=1)
    np.testing.assert_allclose(description.vector, ring_key / np.linalg.norm(ring_key), rtol=1e-5)
    assert description.vector.dtype == np.float32 and description.vector.shape == (encoder.dim,)
    # ring key is invariant to yaw up to the sector quantisation
    rotated = encoder.encode(rotate_yaw(structured_scene, 1.0))
    assert float(rotated @ description.vector) > 0.999


@pytest.mark.parametrize("degrees", [0.0, 37.0, 90.0, -120.0, 179.0])
def test_yaw_recovers_a_known_rotation(encoder, structured_scene, degrees):
    candidate = encoder.describe(structured_scene)
    query = encoder.describe(rotate_yaw(structured_scene, np.radians(degrees)))  # query = Rz(d) candidate
    result = encoder.rerank(query.payload, candidate.payload[None])
    # candidate_R_query = Rz(-d)
    error = (np.degrees(result.yaws[0]) + degrees + 180) % 360 - 180
    assert abs(error) <= 6.0
    assert result.distances[0] < 0.05


def test_rerank_of_a_scan_with_itself_is_zero(encoder, structured_scene):
    description = encoder.describe(structured_scene)
    result = encoder.rerank(description.payload, np.stack([description.payload] * 3))
    np.testing.assert_allclose(result.distances, 0.0, atol=1e-9)
    np.testing.assert_allclose(result.yaws, 0.0, atol=1e-12)


def test_kitti08_revisit_is_nearest_with_yaw_149(encoder):
    query = encoder.describe(read_kitti("kitti08_pair/000720.bin"))
    others = [encoder.describe(read_kitti(name)) for name in KITTI_OTHERS]
    result = encoder.rerank(query.payload, np.stack([other.payload for other in others]))
    assert KITTI_OTHERS[int(result.distances.argmin())] == "kitti08_pair/001500.bin"
    # the ring-key cosine (the FAISS candidate score) ranks it first too
    assert int(np.argmax([query.vector @ other.vector for other in others])) == 0
    # ICP (open3d, 0.5 m voxels, 1 m threshold, fitness 0.95) gives 1500_R_720 = Rz(+148.7 deg)
    assert abs(np.degrees(result.yaws[0]) - 148.7) <= 6.0


def test_bad_input_is_refused_with_a_clear_message(encoder):
    with pytest.raises(EncoderError, match=r"shape \(N, 3\) or \(N, 4\)"):
        encoder.describe(np.zeros((10, 2), dtype=np.float32))
    with pytest.raises(EncoderError, match="no points within 80.0 m"):
        encoder.describe(np.array([[100.0, 0.0, 1.0]], dtype=np.float32))
    with pytest.raises(EncoderError, match="no points within"):
        encoder.describe(np.full((5, 3), np.nan, dtype=np.float32))
    with pytest.raises(EncoderError, match=r"shape \(20, 60\)"):
        encoder.rerank(np.zeros((20, 60)), np.zeros((2, 20, 30)))
    with pytest.raises(EncoderError, match="rings and sectors"):
        ScanContext(rings=0)


def test_registry_and_config_hash():
    assert "scancontext" in available_encoders()
    default, same, other = get_encoder("scancontext"), ScanContext(), get_encoder("scancontext", rings=10)
    assert default.config_hash == same.config_hash != other.config_hash
    assert other.dim == 10 and default.identity["config"]["max_range"] == 80.0
    with pytest.raises(EncoderError, match="unknown encoder 'nope'; expected one of .*scancontext"):
        get_encoder("nope")
    with pytest.raises(EncoderError, match="bad options for encoder 'scancontext'"):
        get_encoder("scancontext", colour="red")


def test_registering_an_encoder():
    register_encoder("test-small-scancontext", lambda **options: ScanContext(rings=5, **options))
    assert "test-small-scancontext" in available_encoders()
    assert get_encoder("test-small-scancontext", sectors=12).config == {**ScanContext(rings=5, sectors=12).config}
    with pytest.raises(EncoderError, match="registered already"):
        register_encoder("scancontext", ScanContext)


def test_a_narrow_field_of_view_gets_its_sectors_across_the_view():
    from lidarplace.scans.sequence import open_sequence

    livox = open_sequence(REAL / "hku_1").read(100).points  # Livox Avia, 70.4 deg across
    all_around, in_view = ScanContext(), ScanContext(fov_deg=70.4)
    assert (all_around.context(livox).any(axis=0)).sum() <= 13
    assert (in_view.context(livox).any(axis=0)).sum() >= 55
    assert "fov_deg" not in all_around.config and in_view.config["fov_deg"] == 70.4
    assert in_view.config_hash != all_around.config_hash
    turned = rotate_yaw(livox, np.radians(10.0))  # query = Rz(10 deg) candidate: 10 deg of the view is lost
    result = in_view.rerank(in_view.describe(turned).payload, in_view.describe(livox).payload[None])
    assert abs(np.degrees(result.yaws[0]) + 10.0) <= 1.5  # candidate_R_query = Rz(-10 deg), to a sector
    assert result.distances[0] < in_view.rerank(in_view.describe(turned).payload, in_view.describe(
        open_sequence(REAL / "hku_1").read(20).points).payload[None]).distances[0]
    with pytest.raises(EncoderError, match=r"fov_deg must be in \(0, 360\]"):
        ScanContext(fov_deg=0)
