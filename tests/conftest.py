from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


# APR config fields of a network that trains a step in milliseconds (coordinates / 80 m: radii 4 and 8 m)
TINY_APR = {"points": 128, "sample_voxel": 0.0, "set_abstraction": [[32, 0.05, 8, [16]], [8, 0.1, 8, [32]],
                                                                    [8, None, None, [32]]],
            "feature_dim": 32, "range_height": 16, "range_width": 64, "range_channels": [8, 16], "range_blocks": [1, 1],
            "range_points": 1000, "attention_heads": 2, "cross_attention_heads": 2, "head_hidden": 16,
            "place_encoder": "", "scene_coordinates": True}
# scene-coordinate config fields of a network as small (no place encoder: no descriptor per view)
TINY_SCR = {"rings": 8, "ring_m": 5.0, "sectors": 16, "width": 8, "dilations": [1, 2], "hidden": 16,
            "place_encoder": ""}


def rotate_yaw(points: np.ndarray, yaw: float) -> np.ndarray:
    """A copy of an (N, 3+) cloud turned by `yaw` radians about z (intensity and other columns kept)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rotated = points.copy()
    rotated[:, 0], rotated[:, 1] = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
    return rotated


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"real fixtures not found at {DATA}; the suite expects ../shared/data beside the checkout")
    return DATA


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module of small models: they gain nothing from two, and lose much when the two
    cores are busy with something else."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
