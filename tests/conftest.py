from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"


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
