"""Map-free pose on held-out maps: train a pose model (`--method scene-coordinates`, the default, or `apr`) on
session 00, choose the epoch and fit the confidence on 01, measure on every frame of 02; and on the real hku_1
run against ScanContext plus registration.

Per world: wall time of this run (preparation included; 0 where the run folder held a finished training),
training time and epochs, median and 90th-percentile position (m) and orientation (deg) errors of the model's
answer on session 02, the share within 2 m and 5 deg, the calibrated confidence checked there (of
the answers with confidence >= 0.9, how many are within 2 m and 5 deg), milliseconds per query; in the run
folder a reliability plot (`reliability.png`), the validation curve (`validation.png`) and a plan view of the
test frames coloured by position error (`errors.png`). A run folder that holds a finished or interrupted
training is resumed, not trained again. A scene-coordinate model also gets a row for its window of earlier
scans (`--window`, `--window-spacing`): session 02's LiDAR odometry brings each frame's window together, and the
worst odometry error within a window is in the row (`reliability_window.png`, `errors_window.png`).

`--hku`: hku_1's frames before its revisits (the first 274) train the model and its last 40 frames (the
revisits) are measured; no validation session exists there, so the last epoch is kept and the confidence is
not calibrated. Beside it, the same 40 frames located against a ScanContext database of the training frames,
each registered against its top 3 places (voxels 0.4, 0.2, 0.1 m, 8 yaw hypotheses; the pose of the fittest
registration, verified or not).

    .venv/bin/python benchmarks/apr.py --worlds var/apr/urban-9101 var/apr/campus-9102 --out var/apr/bench \\
        --minutes 25 [--method apr --epochs 150 [--apr-config '{"point_backbone": "randla"}']]
        [--scr-config '{"grid": "cartesian"}'] [--kp-cl 2] [--window 5 --window-spacing 15] [--hku] [--threads 2]

Every pose model on the same worlds and budget in one table: `benchmarks/pose_models.py`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lidarplace.localisation.odometry import lidar_odometry
from lidarplace.models.apr_config import AprConfig, preset
from lidarplace.models.pose_common import PoseModelError
from lidarplace.models.scene_coordinates import KP_CL_DIM, ScrConfig, window_frames
from lidarplace.scans.poses import pose_errors, travelled
from lidarplace.scans.sensor_inference import infer_sensor
from lidarplace.scans.sequence import open_sequence, write_sequence
from lidarplace.training.apr import TrainingConfig, error_summary, train_pose_model
from lidarplace.training.scene_coordinates import ScrTrainingConfig, train_scene_coordinates

HKU = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "hku_1"
HKU_TEST = 40


def summary(poses: np.ndarray, truth: np.ndarray) -> tuple[dict, np.ndarray]:
    """The error summary of poses against the truth, with the share within 2 m and 5 deg, and which are."""
    position, rotation = pose_errors(poses, truth)
    right = (position <= 2.0) & (np.degrees(rotation) <= 5.0)
    return {**error_summary(position, np.degrees(rotation)), "within_2m_5deg": float(right.mean())}, right


def plot_reliability(confidence: np.ndarray, right: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.linspace(0.0, 1.0, 11)
    bins = np.clip(np.digitize(confidence, edges) - 1, 0, 9)
    centres, shares, counts = [], [], []
    for b in range(10):
        chosen = bins == b
        if chosen.any():
            centres.append(confidence[chosen].mean())
            shares.append(right[chosen].mean())
            counts.append(int(chosen.sum()))
    figure, axis = plt.subplots(figsize=(5, 5))
    axis.plot([0, 1], [0, 1], "--", color="grey", label="perfectly calibrated")
    axis.plot(centres, shares, "o-", label="confidence")
    for x, y, n in zip(centres, shares, counts, strict=True):
        axis.annotate(str(n), (x, y), textcoords="offset points", xytext=(4, -10), fontsize=7)
    axis.set_xlabel("confidence (mean of the bin)")
    axis.set_ylabel("share within 2 m and 5 deg")
    axis.set_title(title, fontsize=9)
    axis.set_xlim(0, 1)
    axis.set_ylim(0, 1.02)
    axis.legend(loc="upper left", fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def plot_error_map(train: np.ndarray, test: np.ndarray, poses: np.ndarray, path: Path, title: str) -> None:
    """Plan view: the training session's positions, and each test frame coloured by its position error."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    error = np.linalg.norm(poses[:, :2, 3] - test[:, :2, 3], axis=1)
    figure, axis = plt.subplots(figsize=(7, 6))
    axis.plot(train[:, 0, 3], train[:, 1, 3], "-", color="lightgrey", lw=4, label="training session")
    band = np.digitize(error, [2.0, 6.0], right=True)
    for index, (colour, label) in enumerate((("tab:green", "within 2 m"), ("tab:orange", "2-6 m"),
                                            ("tab:red", "over 6 m"))):
        chosen = band == index
        axis.scatter(test[chosen, 0, 3], test[chosen, 1, 3], s=9, color=colour, label=f"{label}: {chosen.sum()}")
    axis.set_aspect("equal")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("y (m)")
    axis.set_title(title, fontsize=9)
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def measure(regressor, sequence) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    poses, confidence, seconds = [], [], []
    for frame in range(len(sequence)):
        points = sequence.read(frame).points
        start = time.perf_counter()
        pose, value = regressor.predict(points)
        seconds.append(time.perf_counter() - start)
        poses.append(pose)
        confidence.append(value)
    errors, right = summary(np.stack(poses), sequence.poses)
    result = {**errors, "frames": len(sequence), "ms_per_query": 1e3 * float(np.median(seconds))}
    return result, np.asarray(confidence), right, np.stack(poses)


def measure_window(regressor, sequence, odometry: np.ndarray) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """`measure` with each frame's window of earlier frames, picked and brought together by `odometry`."""
    path_m, clouds = travelled(odometry), {}
    poses, confidence, seconds = [], [], []
    for frame in range(len(sequence)):
        chosen = window_frames(path_m, frame, regressor.window)
        for index in chosen:
            if index not in clouds:
                clouds[index] = sequence.read(index).points
        start = time.perf_counter()
        pose, value = regressor.predict_window([clouds[i] for i in chosen],
                                               np.linalg.inv(odometry[frame]) @ odometry[chosen])
        seconds.append(time.perf_counter() - start)
        poses.append(pose)
        confidence.append(value)
        clouds = {index: cloud for index, cloud in clouds.items() if index in chosen}
    errors, right = summary(np.stack(poses), sequence.poses)
    result = {**errors, "frames": len(sequence), "ms_per_query": 1e3 * float(np.median(seconds))}
    return result, np.asarray(confidence), right, np.stack(poses)


def odometry_drift(odometry: np.ndarray, truth: np.ndarray, window) -> float:
    """The largest position error of any window's scan in its newest scan's frame, odometry against the truth."""
    path_m, worst = travelled(odometry), 0.0
    for frame in range(len(truth)):
        chosen = window_frames(path_m, frame, window)
        estimated = np.linalg.inv(odometry[frame]) @ odometry[chosen]
        true = np.linalg.inv(truth[frame]) @ truth[chosen]
        worst = max(worst, float(pose_errors(estimated, true)[0].max()))
    return worst


def train(maps: list[Path], validation: Path | None, out: Path, args) -> tuple:
    sensor = infer_sensor(open_sequence(maps[0]))
    budget = {"max_minutes": args.minutes, **({} if args.epochs is None else {"epochs": args.epochs})}
    started = time.perf_counter()
    if args.method == "apr":
        config = TrainingConfig(**budget, model=preset(args.preset, **args.apr_config, sensor=sensor))
        regressor = train_pose_model(maps, out, config, validation, args.cache)
    else:
        fields = {**({"contrastive_dim": KP_CL_DIM} if args.kp_cl else {}), **args.scr_config, "sensor": sensor}
        config = ScrTrainingConfig(**budget, model=ScrConfig.from_dict(fields), contrastive_weight=args.kp_cl,
                                   window_scans=args.window, window_spacing_m=args.window_spacing)
        regressor = train_scene_coordinates(maps, out, config, validation, args.cache)
    return regressor, sensor, time.perf_counter() - started


def world_rows(world: Path, args) -> list[dict]:
    out = args.out / world.name
    regressor, sensor, wall = train([world / "00"], world / "01", out, args)
    test = open_sequence(world / "02")
    training = {"sensor": sensor, "training_minutes": regressor.info["seconds"] / 60,
                "epochs": regressor.info["epochs"], "best_epoch": regressor.info["best_epoch"],
                "this_run_minutes": wall / 60}
    rows = [{"world": world.name, **training, **measured(regressor, test, measure(regressor, test), out, "")}]
    if getattr(regressor, "window", None) is not None:  # a scene-coordinate model fitted with a window
        started = time.perf_counter()
        odometry = lidar_odometry(test)
        window = regressor.window
        rows.append({"world": f"{world.name} window {window.scans}x{window.spacing_m:g} m", **training,
                     "odometry_seconds": time.perf_counter() - started,
                     "odometry_worst_m": odometry_drift(odometry, test.poses, window),
                     **measured(regressor, test, measure_window(regressor, test, odometry), out, "_window")})
    return rows


def measured(regressor, test, measurement: tuple, out: Path, suffix: str) -> dict:
    """A row's figures from `measure`'s answer, with its reliability plot and error map drawn."""
    result, confidence, right, poses = measurement
    confident = confidence >= 0.9
    what = f"{out.name}, session 02{suffix.replace('_', ', ')}"
    plot_reliability(confidence, right, out / f"reliability{suffix}.png", what)
    plot_error_map(open_sequence(Path(regressor.info["sequences"][0])).poses, test.poses, poses,
                   out / f"errors{suffix}.png", f"{what}: position error of each frame")
    return {**result, "confident": int(confident.sum()),
            "confident_within": float(right[confident].mean()) if confident.any() else None}


def hku_rows(args) -> list[dict]:
    source = open_sequence(HKU)
    split = len(source) - HKU_TEST
    folders = {}
    for name, frames in (("train", range(split)), ("test", range(split, len(source)))):
        folder = args.out / "hku_1" / name
        folders[name] = folder
        if not (folder / "poses.txt").is_file():
            write_sequence(folder, [source.read(i).points for i in frames], source.poses[list(frames)],
                           source.times[list(frames)])
        (folder / "world.json").write_text(json.dumps({"sensor": "livox-avia"}))
    test = open_sequence(folders["test"])
    regressor, sensor, wall = train([folders["train"]], None, args.out / "hku_1" / args.method, args)
    result, _, _, _ = measure(regressor, test)
    rows = [{"world": f"hku_1 {args.method}", "sensor": sensor, "this_run_minutes": wall / 60,
             "training_minutes": regressor.info["seconds"] / 60,
             "epochs": regressor.info["epochs"], "best_epoch": regressor.info["best_epoch"], **result}]

    from lidarplace.index.build import build_database
    from lidarplace.index.database import PlaceDatabase
    from lidarplace.localisation.locate import Localiser
    from lidarplace.localisation.place_scans import keep_place_scans
    from lidarplace.localisation.verify import RegistrationConfig
    from lidarplace.models.scancontext import ScanContext

    db = args.out / "hku_1" / "scancontext"
    if not db.exists():
        build_database(folders["train"], db, ScanContext())
        keep_place_scans(db, folders["train"], voxel_size=0.1)
    registration = RegistrationConfig(voxel_sizes=(0.4, 0.2, 0.1), yaw_hypotheses=8)  # as docs/pose.md for hku_1
    poses, seconds = [], []
    with PlaceDatabase.open(db) as database:
        localiser = Localiser(database, ScanContext(), registration=registration)
        for frame in range(len(test)):
            start = time.perf_counter()
            answer = localiser.locate(test.read(frame).points, top_n=5, verify_top=3)
            seconds.append(time.perf_counter() - start)
            fittest = max(answer.verification.candidates, key=lambda c: c.registration.fitness)
            poses.append(fittest.world_T_query)
    rows.append({"world": "hku_1 ScanContext + registration", "sensor": "livox-avia",
                 **summary(np.stack(poses), test.poses)[0], "frames": len(test),
                 "ms_per_query": 1e3 * float(np.median(seconds))})
    return rows


def config_overrides(name: str, build):
    """An argparse type: a JSON object of `name` fields, checked (by `build(values)`) before anything is trained."""

    def parse(text: str) -> dict:
        try:
            values = json.loads(text)
        except json.JSONDecodeError as error:
            raise argparse.ArgumentTypeError(f"not JSON ({error}): {text!r}") from None
        if not isinstance(values, dict):
            raise argparse.ArgumentTypeError(f"expected a JSON object of {name} fields, got {text!r}")
        try:
            build(values)
        except (TypeError, PoseModelError) as error:
            raise argparse.ArgumentTypeError(f"{error}; expected fields of {name}") from None
        return values

    return parse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, nargs="*", default=[], help="`lidarplace simulate` outputs, 3 sessions")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--cache", type=Path, default=None, help="prepared frames (default DATA/cache/apr)")
    parser.add_argument("--method", choices=("scene-coordinates", "apr"), default="scene-coordinates")
    parser.add_argument("--preset", default="cpu", help="apr only")
    parser.add_argument("--scr-config", type=config_overrides("ScrConfig", ScrConfig.from_dict), default={},
                        help="scene-coordinates only: ScrConfig fields to change, as JSON")
    parser.add_argument("--apr-config", type=config_overrides("AprConfig", lambda values: AprConfig(**values)),
                        default={}, help='apr only: AprConfig fields to change, as JSON, e.g. '
                                         '\'{"point_backbone": "randla"}\'')
    parser.add_argument("--kp-cl", type=float, default=0.0,
                        help="scene-coordinates only: weight of PELoc's key-point contrastive loss (paper: 2)")
    parser.add_argument("--epochs", type=int, default=None, help="default: the method's")
    parser.add_argument("--minutes", type=float, default=60.0, help="training wall-time budget per map")
    parser.add_argument("--window", type=int, default=5,
                        help="scene-coordinates: also measure the window of this many scans (>= 2; 0: none), "
                             "their poses from LiDAR odometry of the test session")
    parser.add_argument("--window-spacing", type=float, default=15.0, help="metres of path between window scans")
    parser.add_argument("--hku", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.scr_config and args.method != "scene-coordinates":
        parser.error("--scr-config sets scene-coordinate options; --method apr takes --preset and --apr-config")
    if args.kp_cl and args.method != "scene-coordinates":
        parser.error("--kp-cl is a scene-coordinate option")
    if args.apr_config and args.method != "apr":
        parser.error("--apr-config sets APR options; --method scene-coordinates takes --scr-config")
    torch.set_num_threads(args.threads)
    rows = [row for world in args.worlds for row in world_rows(world, args)]
    if args.hku:
        rows += hku_rows(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "apr_benchmark.json").write_text(json.dumps({"method": args.method, "rows": rows}, indent=2))
    print(f"method: {args.method}")
    print(f"{'map':<40} {'wall min':>8} {'train min':>9} {'epochs':>7} {'pos med':>8} {'pos p90':>8} {'ori med':>8} "
          f"{'ori p90':>8} "
          f"{'<=2m5d':>7} {'conf>=.9':>9} {'ms':>6}")
    for row in rows:
        confident = "" if row.get("confident") is None else \
            f"{row['confident']}:{row['confident_within']:.2f}" if row["confident"] else "0"
        train_minutes = f"{row['training_minutes']:.1f}" if "training_minutes" in row else ""
        wall = f"{row['this_run_minutes']:.1f}" if "this_run_minutes" in row else ""
        epochs = f"{row['best_epoch']}/{row['epochs']}" if "epochs" in row else ""
        print(f"{row['world']:<40} {wall:>8} {train_minutes:>9} {epochs:>7} {row['position_median_m']:8.2f} "
              f"{row['position_p90_m']:8.2f} {row['orientation_median_deg']:8.2f} {row['orientation_p90_deg']:8.2f} "
              f"{row['within_2m_5deg']:7.2f} {confident:>9} {row['ms_per_query']:6.1f}")
    print(f"table: {args.out / 'apr_benchmark.json'}")


if __name__ == "__main__":
    main()
