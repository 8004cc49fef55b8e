"""Pose benchmark on a simulated world: APR and verified poses of a query session against a one-session map.

Sessions: 00 is the map (database, place scans, APR training), 01 calibrates the verification thresholds, 02
is queried (its revisits of 00 are same-direction, reverse and lateral). Prints the pose errors of APR and of
verified poses (all queries and where top-1 is right, by revisit kind), the precision and recall of
verification, and milliseconds per query for description + search, APR and registration.

    .venv/bin/python benchmarks/pose.py --out /tmp/pose-bench [--frames 120] [--apr-epochs 80] [--threads 1]
        [--registration small-gicp|gicp|point-to-plane] [--recalibrate]

The APR's own benchmark (held-out worlds, hku_1, confidence) is `benchmarks/apr.py`.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from lidarplace.evaluation.pose import estimates_from_located, evaluate_poses, write_pose_report
from lidarplace.index.build import build_database
from lidarplace.index.database import PlaceDatabase
from lidarplace.localisation.calibrate import Tolerance, calibrate_database
from lidarplace.localisation.locate import Localiser, database_encoder
from lidarplace.localisation.place_scans import keep_place_scans
from lidarplace.localisation.verify import METHODS, Calibration, RegistrationConfig
from lidarplace.models.scancontext import ScanContext
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import KINDS, classify_revisits, simulate


def _line(name: str, stats: dict) -> str:
    if not stats["count"]:
        return f"  {name:<28} no poses"
    return (f"  {name:<28} n={stats['count']:4d}  position median {stats['position_median_m']:.3f} m "
            f"(mean {stats['position_mean_m']:.3f})  orientation median {stats['orientation_median_deg']:.3f} deg "
            f"(mean {stats['orientation_mean_deg']:.3f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--world", default="urban")
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--apr-epochs", type=int, default=0,
                        help="APR training epochs on session 00, validated on 01 (0: no APR)")
    parser.add_argument("--verify-top", type=int, default=3)
    parser.add_argument("--recalibrate", action="store_true", help="calibrate again even if the db has one")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--registration", choices=METHODS, default=RegistrationConfig().method,
                        help="registration method of calibration and queries (with another than the db's "
                             "calibration was fitted with, pass --recalibrate)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    registration = RegistrationConfig(method=args.registration)
    out = args.out
    started = time.perf_counter()
    if not (out / "sim" / "world.json").is_file():
        simulate(args.world, args.seed, 3, args.frames, args.sensor, out / "sim", progress=False)
    print(f"simulated {args.world}/{args.sensor}: 3 sessions x {args.frames} frames "
          f"({time.perf_counter() - started:.0f} s)")
    db = out / "db"
    if not db.exists():
        build_database(out / "sim" / "00", db, ScanContext())
        keep_place_scans(db, out / "sim" / "00")
    started = time.perf_counter()
    calibration = Calibration.load(db)
    if not calibration.calibrated or args.recalibrate:
        calibration = calibrate_database(db, out / "sim" / "01", every=2, config=registration)
    print(f"registration: {args.registration}, voxels {registration.voxel_sizes}")
    print(f"calibrated on session 01 ({time.perf_counter() - started:.0f} s): "
          f"{json.dumps(calibration.report)}")
    pose_model = None
    if args.apr_epochs:
        from lidarplace.models.apr_config import preset
        from lidarplace.training.apr import TrainingConfig, train_pose_model

        started = time.perf_counter()
        pose_model = train_pose_model([out / "sim" / "00"], out / "apr", TrainingConfig(
            epochs=args.apr_epochs, model=preset("cpu", sensor=args.sensor)), validation=out / "sim" / "01")
        print(f"APR trained on session 00, {args.apr_epochs} epochs ({time.perf_counter() - started:.0f} s)")

    query = open_sequence(out / "sim" / "02")
    with PlaceDatabase.open(db) as database:
        localiser = Localiser(database, database_encoder(database), pose_model, registration=registration)
        located = localiser.locate_sequence(query, top_n=5, verify_top=args.verify_top)
    estimates, confidences, top1 = estimates_from_located(located)
    result = evaluate_poses(query.poses, estimates, top1, confidences=confidences)
    map_positions = open_sequence(out / "sim" / "00").poses[:, :2, 3]
    report = out / ("report" if pose_model is None else "report-apr")
    write_pose_report(report, result, query.poses, estimates, map_positions)

    tolerance = Tolerance()
    verified = np.array([a.pose_source == "verified" for a in located])
    right = np.zeros(len(located), bool)
    reachable = np.zeros(len(located), bool)  # some registered candidate gives a right pose
    for i, answer in enumerate(located):
        for candidate in answer.verification.candidates:
            position, rotation = pose_errors(candidate.world_T_query[None], query.poses[i][None])
            good = position[0] <= tolerance.max_position_error and rotation[0] <= tolerance.max_rotation_error
            reachable[i] |= good
            right[i] |= good and candidate is answer.verification.best
    kinds = classify_revisits([open_sequence(out / "sim" / "00").poses, query.poses],
                              [open_sequence(out / "sim" / "00").times, query.times + 1e6])[1]

    counts = np.bincount(kinds, minlength=len(KINDS)).tolist()
    print(f"\nqueries: {result['queries']}, top-1 right (<= 3 m): {result['top1_right']}, "
          f"revisits of the map by kind: {dict(zip(KINDS, counts, strict=True))}")
    for name, method in result["methods"].items():
        print(f"{name}: coverage {method['coverage']:.3f}")
        print(_line("all", method["all"]))
        print(_line("top-1 right", method["top1_right"]))
        errors = np.asarray(method["position_errors_m"]), np.asarray(method["orientation_errors_deg"])
        top1_right = np.linalg.norm(top1 - query.poses[:, :2, 3], axis=1) <= 3.0
        for k, kind in enumerate(KINDS[1:], 1):
            chosen = (kinds == k) & top1_right & np.isfinite(errors[0])
            if chosen.any():
                print(f"  top-1 right, {kind:<16} n={chosen.sum():4d}  position median "
                      f"{np.median(errors[0][chosen]):.3f} m  orientation median "
                      f"{np.median(errors[1][chosen]):.3f} deg")
    precision = right[verified].mean() if verified.any() else float("nan")
    recall = right.sum() / max(reachable.sum(), 1)
    print(f"verification: {verified.sum()} verified of {len(located)}; precision {precision:.3f}, recall "
          f"{recall:.3f} (of the {reachable.sum()} queries with a right candidate among the registered)")
    for key in ("encode", "search", "apr", "verify"):
        values = [a.timings_ms[key] for a in located if key in a.timings_ms]
        if values:
            print(f"ms per query, {key:<12}: median {np.median(values):7.1f}  mean {np.mean(values):7.1f}"
                  + (f"  ({args.verify_top} candidates)" if key == "verify" else ""))
    print(f"report: {report} (machine shared with other work: timings are noisy)")


if __name__ == "__main__":
    main()
