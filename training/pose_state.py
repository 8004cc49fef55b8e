"""What the two map-free pose trainings (`training.apr`, `training.scene_coordinates`) share: the cosine
learning-rate schedule, the resumable train state, and the logistic fit of a confidence."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
import torch

from lidarplace.files import write_atomic
from lidarplace.models.pose_common import ConfidenceModel, PoseModelError


def cosine_schedule(optimiser: torch.optim.Optimizer, steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """The learning rate falls from its peak to 0 along a cosine over `steps`, and stays there."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step / steps, 1.0))))


def resume(path: Path, net, optimiser, schedule, rng: np.random.Generator, identity: dict) -> tuple[list, dict, int]:
    """(history, best, epoch) of the run saved at `path`, its weights, optimiser, schedule and random states
    restored; ([], None, 0) where there is none. A run of other options or another map (`identity`) is refused."""
    if not path.is_file():
        return [], None, 0
    state = torch.load(path, weights_only=False)
    if any(state.get(key) != value for key, value in identity.items()):
        raise PoseModelError(f"{path.parent}: holds a run with other training options or another map; pass "
                             f"another --out or remove {path} to start again")
    net.load_state_dict(state["net"])
    optimiser.load_state_dict(state["optimiser"])
    schedule.load_state_dict(state["schedule"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    return state["history"], state["best"], state["epoch"]


def save_state(path: Path, net, optimiser, schedule, rng: np.random.Generator, history: list, best: dict,
               epoch: int, identity: dict) -> None:
    buffer = io.BytesIO()
    torch.save({"net": net.state_dict(), "optimiser": optimiser.state_dict(), "schedule": schedule.state_dict(),
                "rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(), "history": history,
                "best": best, "epoch": epoch, **identity}, buffer)
    write_atomic(path, buffer.getvalue())


def logistic_confidence(features: np.ndarray, right: np.ndarray, position_m: float = 2.0,
                        orientation_deg: float = 5.0) -> ConfidenceModel:
    """A logistic model of whether a pose is right (`right`: within the tolerances) from log(1 + features)."""
    from sklearn.linear_model import LogisticRegression

    features = np.log1p(np.asarray(features, np.float64))
    if right.all() or not right.any():  # one class: the share, shrunk towards 1/2, whatever the features
        share = (right.sum() + 1.0) / (len(right) + 2.0)
        return ConfidenceModel((float(np.log(share / (1.0 - share))), *[0.0] * features.shape[1]), position_m,
                               orientation_deg)
    model = LogisticRegression(C=10.0).fit(features, right)
    return ConfidenceModel((float(model.intercept_[0]), *(float(w) for w in model.coef_[0])), position_m,
                           orientation_deg)
