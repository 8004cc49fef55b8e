"""Protocol `pose`: position and orientation errors of estimated query poses against ground truth.

Works on poses only (any method: APR, verified registration, ...). For each method: how many queries it gave a
pose for, mean and median position error (m, 3-D) and orientation error (degrees, the angle of R_est^T R_true),
over all its poses and over the queries whose top-1 retrieved place is right (within `positive_radius`, 2-D),
as in APR-BiCA Tables 3-4; cumulative error plots (APR-BiCA Figs. 4-5) and a trajectory plot.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydantic import BaseModel, ConfigDict, Field  # noqa: E402

from lidarplace.evaluation.report import save_figure  # noqa: E402
from lidarplace.files import write_atomic  # noqa: E402
from lidarplace.localisation.locate import Located  # noqa: E402
from lidarplace.scans.poses import pose_errors  # noqa: E402


class PoseProtocol(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "pose"
    positive_radius: float = Field(3.0, gt=0, description="metres (2-D): a top-1 place this close is right")


def _statistics(position: np.ndarray, rotation_deg: np.ndarray) -> dict:
    if len(position) == 0:
        return {"count": 0, "position_mean_m": None, "position_median_m": None,
                "orientation_mean_deg": None, "orientation_median_deg": None}
    return {"count": int(len(position)), "position_mean_m": float(position.mean()),
            "position_median_m": float(np.median(position)), "orientation_mean_deg": float(rotation_deg.mean()),
            "orientation_median_deg": float(np.median(rotation_deg))}


def evaluate_poses(truth: np.ndarray, estimates: dict[str, np.ndarray], top1_positions: np.ndarray | None = None,
                   protocol: PoseProtocol = PoseProtocol()) -> dict:
    """`estimates[name]` is (N, 4, 4) like `truth`, NaN where the method gave no pose; `top1_positions` (N, 2)
    are the world x, y of each query's top-1 place (NaN where none)."""
    truth = np.asarray(truth, np.float64)
    if truth.ndim != 3 or truth.shape[1:] != (4, 4):
        raise ValueError(f"expected ground-truth poses of shape (N, 4, 4), got {truth.shape}")
    top1_right = np.ones(len(truth), bool)
    if top1_positions is not None:
        top1_positions = np.asarray(top1_positions, np.float64)
        if top1_positions.shape != (len(truth), 2):
            raise ValueError(f"expected top-1 positions of shape ({len(truth)}, 2), got {top1_positions.shape}")
        with np.errstate(invalid="ignore"):
            top1_right = np.linalg.norm(top1_positions - truth[:, :2, 3], axis=1) <= protocol.positive_radius
    result = {"protocol": protocol.model_dump(), "queries": int(len(truth)),
              "top1_right": int(top1_right.sum()), "methods": {}}
    for name, poses in estimates.items():
        poses = np.asarray(poses, np.float64)
        if poses.shape != truth.shape:
            raise ValueError(f"{name}: expected poses of shape {truth.shape}, got {poses.shape}")
        present = np.isfinite(poses).all(axis=(1, 2))
        position = np.full(len(truth), np.nan)
        rotation = np.full(len(truth), np.nan)
        if present.any():
            position[present], angle = pose_errors(poses[present], truth[present])
            rotation[present] = np.degrees(angle)
        result["methods"][name] = {
            "coverage": float(present.mean()), "all": _statistics(position[present], rotation[present]),
            "top1_right": _statistics(position[present & top1_right], rotation[present & top1_right]),
            "position_errors_m": position.tolist(), "orientation_errors_deg": rotation.tolist()}
    return result


def estimates_from_located(located: list[Located]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The verified and APR poses of `locate` answers (NaN where none) and the x, y of the places their
    descriptor ranked first (not the pose-ranked first, which the verified pose chose)."""
    missing = np.full((4, 4), np.nan)
    verified = np.stack([a.pose if a.pose_source == "verified" else missing for a in located])
    estimates = {"verified": verified}
    if any(a.apr_pose is not None for a in located):
        estimates["apr"] = np.stack([a.apr_pose if a.apr_pose is not None else missing for a in located])
    tops = [a.retrieved[0] if a.retrieved else None for a in located]
    top1 = np.array([top.place.pose[:2, 3] if top is not None and top.place.pose is not None else (np.nan, np.nan)
                     for top in tops], np.float64).reshape(-1, 2)
    return estimates, top1


def plot_cumulative_errors(result: dict, path: Path) -> None:
    figure, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for name, method in result["methods"].items():
        for axes, key in ((left, "position_errors_m"), (right, "orientation_errors_deg")):
            errors = np.sort(np.asarray(method[key], np.float64))
            errors = np.maximum(errors[np.isfinite(errors)], 1e-3)  # the log axis starts at 0.001
            if len(errors):
                share = 100.0 * np.arange(1, len(errors) + 1) / result["queries"]
                axes.step(errors, share, where="post", label=f"{name} (median {np.median(errors):.3g})")
    left.set(xlabel="position error (m)", ylabel="queries within the error (%)", xscale="log", ylim=(0, 101),
             title="cumulative position error")
    right.set(xlabel="orientation error (deg)", xscale="log", ylim=(0, 101), title="cumulative orientation error")
    for axes in (left, right):
        axes.grid(True, which="both", alpha=0.3)
        if axes.get_legend_handles_labels()[0]:
            axes.legend(loc="lower right", fontsize=8)
    save_figure(figure, path)


def plot_trajectory(truth: np.ndarray, estimates: dict[str, np.ndarray], path: Path,
                    map_positions: np.ndarray | None = None) -> None:
    figure, axes = plt.subplots(figsize=(6.5, 6))
    if map_positions is not None:
        axes.plot(map_positions[:, 0], map_positions[:, 1], "-", color="0.8", linewidth=3, label="map")
    axes.plot(truth[:, 0, 3], truth[:, 1, 3], "k-", linewidth=1.2, label="ground truth")
    for (name, poses), marker in zip(estimates.items(), "o^sx", strict=False):
        poses = np.asarray(poses)
        axes.plot(poses[:, 0, 3], poses[:, 1, 3], marker, markersize=3, linestyle="none", label=name)
    axes.set(xlabel="x (m)", ylabel="y (m)", title="query trajectory: ground truth and estimates")
    axes.set_aspect("equal", adjustable="datalim")
    axes.grid(True, alpha=0.3)
    axes.legend(fontsize=8)
    save_figure(figure, path)


def write_pose_report(folder: str | os.PathLike, result: dict, truth: np.ndarray, estimates: dict[str, np.ndarray],
                      map_positions: np.ndarray | None = None) -> dict[str, Path]:
    """pose_report.json, pose_errors.png (cumulative) and trajectory.png in `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {name: folder / name for name in ("pose_report.json", "pose_errors.png", "trajectory.png")}
    summary = {**result, "methods": {name: {key: value for key, value in method.items() if key in
                                            ("coverage", "all", "top1_right")}
                                     for name, method in result["methods"].items()}}
    write_atomic(paths["pose_report.json"], (json.dumps(summary, indent=2) + "\n").encode())
    plot_cumulative_errors(result, paths["pose_errors.png"])
    plot_trajectory(truth, estimates, paths["trajectory.png"], map_positions)
    return paths
