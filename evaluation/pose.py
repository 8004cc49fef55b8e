"""Protocol `pose`: position and orientation errors of estimated query poses against ground truth.

Works on poses only (any method: APR, verified registration, the answer's best pose, ...). For each method: how
many queries it gave a pose for, mean, median and 90th-percentile position error (m, 3-D) and orientation error
(degrees, the angle of R_est^T R_true), over all its poses and over the queries whose top-1 retrieved place is
right (within `positive_radius`, 2-D), as in APR-BiCA Tables 3-4; the share of all queries whose pose is right
(within `right_position_m` and `right_orientation_deg`; a query without a pose is not right); and, given each
pose's confidence, a reliability table (confidence bins, how many poses, the share right) and the share of all
queries answered with a confidence of at least `confident` and the share of those right. Files: the JSON report,
cumulative error plots (APR-BiCA Figs. 4-5), a trajectory plot, a reliability plot and a CSV of one row per query
and method.
"""

from __future__ import annotations

import csv
import io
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
from lidarplace.localisation.calibrate import Tolerance  # noqa: E402
from lidarplace.localisation.locate import Located  # noqa: E402
from lidarplace.scans.poses import pose_errors  # noqa: E402

RIGHT = Tolerance()  # the product's one "right": 2 m and 5 deg


class PoseProtocol(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "pose"
    positive_radius: float = Field(3.0, gt=0, description="metres (2-D): a top-1 place this close is right")
    right_position_m: float = Field(RIGHT.max_position_error, gt=0,
                                    description="metres (3-D): a pose this close is right ...")
    right_orientation_deg: float = Field(float(np.degrees(RIGHT.max_rotation_error)), gt=0,
                                         description="... and turned at most this much")
    bins: int = Field(10, ge=1, description="equal confidence bins of the reliability table, over [0, 1]")
    confident: float = Field(0.9, ge=0, le=1, description="a confidence at least this counts as confident")


def _statistics(position: np.ndarray, rotation_deg: np.ndarray) -> dict:
    if len(position) == 0:
        return {"count": 0, "position_mean_m": None, "position_median_m": None, "position_p90_m": None,
                "orientation_mean_deg": None, "orientation_median_deg": None, "orientation_p90_deg": None}
    return {"count": int(len(position)), "position_mean_m": float(position.mean()),
            "position_median_m": float(np.median(position)), "position_p90_m": float(np.percentile(position, 90)),
            "orientation_mean_deg": float(rotation_deg.mean()),
            "orientation_median_deg": float(np.median(rotation_deg)),
            "orientation_p90_deg": float(np.percentile(rotation_deg, 90))}


def reliability(confidence: np.ndarray, right: np.ndarray, bins: int = 10) -> list[dict]:
    """Per confidence bin [i/bins, (i+1)/bins) (the last one closed): how many poses fall in it and the share of
    them right (None where none does); a NaN confidence (no pose) falls in none."""
    confidence, right = np.asarray(confidence, np.float64), np.asarray(right, bool)
    known = np.isfinite(confidence)
    index = np.clip(np.floor(confidence[known] * bins), 0, bins - 1).astype(int)
    table = []
    for b in range(bins):
        chosen = right[known][index == b]
        table.append({"low": b / bins, "high": (b + 1) / bins, "count": int(len(chosen)),
                      "right": float(chosen.mean()) if len(chosen) else None})
    return table


def evaluate_poses(truth: np.ndarray, estimates: dict[str, np.ndarray], top1_positions: np.ndarray | None = None,
                   protocol: PoseProtocol = PoseProtocol(), confidences: dict[str, np.ndarray] | None = None) -> dict:
    """`estimates[name]` is (N, 4, 4) like `truth`, NaN where the method gave no pose; `top1_positions` (N, 2)
    are the world x, y of each query's top-1 place (NaN where none); `confidences[name]` (N,), where given, the
    confidence of each of the method's poses (NaN where none)."""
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
        right = present & (position <= protocol.right_position_m) & (rotation <= protocol.right_orientation_deg)
        method = {
            "coverage": float(present.mean()), "right": float(right.mean()),
            "all": _statistics(position[present], rotation[present]),
            "top1_right": _statistics(position[present & top1_right], rotation[present & top1_right]),
            "position_errors_m": position.tolist(), "orientation_errors_deg": rotation.tolist(),
            "right_each": right.tolist()}
        if confidences is not None and name in confidences:
            confidence = np.asarray(confidences[name], np.float64)
            if confidence.shape != (len(truth),):
                raise ValueError(f"{name}: expected {len(truth)} confidences, got an array of {confidence.shape}")
            confidence = np.where(present, confidence, np.nan)
            with np.errstate(invalid="ignore"):
                confident = confidence >= protocol.confident
            method.update(confidences=confidence.tolist(), reliability=reliability(confidence, right, protocol.bins),
                          confident={"share": float(confident.mean()),
                                     "right": float(right[confident].mean()) if confident.any() else None})
        result["methods"][name] = method
    return result


def estimates_from_located(located: list[Located]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray],
                                                             np.ndarray]:
    """The verified, APR and best poses of `locate` answers (NaN where none), their confidences, and the x, y of
    the places their descriptor ranked first (not the pose-ranked first, which the verified pose chose)."""
    missing = np.full((4, 4), np.nan)
    verified = [a.pose_source == "verified" for a in located]
    estimates = {"verified": np.stack([a.pose if v else missing for a, v in zip(located, verified, strict=True)])}
    confidences = {"verified": np.array([a.confidence if v else np.nan
                                         for a, v in zip(located, verified, strict=True)])}
    if any(a.apr_pose is not None for a in located):
        estimates["apr"] = np.stack([a.apr_pose if a.apr_pose is not None else missing for a in located])
        confidences["apr"] = np.array([np.nan if a.apr_confidence is None else a.apr_confidence for a in located])
    estimates["best"] = np.stack([missing if a.pose is None else a.pose for a in located])
    confidences["best"] = np.array([np.nan if a.pose is None else a.confidence for a in located])
    tops = [a.retrieved[0] if a.retrieved else None for a in located]
    top1 = np.array([top.place.pose[:2, 3] if top is not None and top.place.pose is not None else (np.nan, np.nan)
                     for top in tops], np.float64).reshape(-1, 2)
    return estimates, confidences, top1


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


def plot_reliability(result: dict, path: Path) -> None:
    """Share right against confidence, per method with confidences: a calibrated one follows the diagonal."""
    figure, axes = plt.subplots(figsize=(5.5, 4.5))
    axes.plot([0, 1], [0, 1], color="0.6", linestyle="--", label="calibrated")
    for name, method in result["methods"].items():
        rows = [row for row in method.get("reliability", ()) if row["count"]]
        if rows:
            axes.plot([(row["low"] + row["high"]) / 2 for row in rows], [row["right"] for row in rows], "o-",
                      label=f"{name} ({sum(row['count'] for row in rows)} poses)")
    protocol = result["protocol"]
    axes.set(xlabel="confidence (bin centre)", ylabel="share right", xlim=(0, 1), ylim=(0, 1.02),
             title=f"reliability: right within {protocol['right_position_m']:g} m and "
                   f"{protocol['right_orientation_deg']:g} deg")
    axes.grid(True, alpha=0.3)
    axes.legend(loc="upper left", fontsize=8)
    save_figure(figure, path)


def pose_rows(result: dict, frames: list[int]) -> list[list]:
    """One row per query and method: frame, method, position error (m), orientation error (deg), confidence,
    right (empty where the method gave no pose or no confidence)."""
    rows = []
    for name, method in result["methods"].items():
        confidences = method.get("confidences", [np.nan] * len(frames))
        for i, frame in enumerate(frames):
            values = (method["position_errors_m"][i], method["orientation_errors_deg"][i], confidences[i])
            rows.append([frame, name, *("" if not np.isfinite(v) else f"{v:.6g}" for v in values),
                         int(method["right_each"][i])])
    return rows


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


SUMMARY = ("coverage", "right", "all", "top1_right", "confident", "reliability")  # a method's keys in the report


def pose_summary(result: dict) -> dict:
    """The result without its per-query lists: what pose_report.json holds."""
    return {**result, "methods": {name: {key: method[key] for key in SUMMARY if key in method}
                                  for name, method in result["methods"].items()}}


def write_pose_report(folder: str | os.PathLike, result: dict, truth: np.ndarray, estimates: dict[str, np.ndarray],
                      map_positions: np.ndarray | None = None, frames: list[int] | None = None) -> dict[str, Path]:
    """pose_report.json, pose_errors.png (cumulative), trajectory.png, reliability.png and pose_answers.csv (one
    row per query and method; `frames`: the queries' frame numbers, default 0, 1, ...) in `folder`."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {name: folder / name for name in ("pose_report.json", "pose_errors.png", "trajectory.png",
                                              "reliability.png", "pose_answers.csv")}
    frames = list(range(result["queries"])) if frames is None else list(frames)
    if len(frames) != result["queries"]:
        raise ValueError(f"expected a frame number for each of the {result['queries']} queries, got {len(frames)}")
    write_atomic(paths["pose_report.json"], (json.dumps(pose_summary(result), indent=2) + "\n").encode())
    table = io.StringIO()
    writer = csv.writer(table, lineterminator="\n")
    writer.writerow(["frame", "method", "position_error_m", "orientation_error_deg", "confidence", "right"])
    writer.writerows(pose_rows(result, frames))
    write_atomic(paths["pose_answers.csv"], table.getvalue().encode())
    plot_cumulative_errors(result, paths["pose_errors.png"])
    plot_trajectory(truth, estimates, paths["trajectory.png"], map_positions)
    plot_reliability(result, paths["reliability.png"])
    return paths
