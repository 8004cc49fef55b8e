"""How many earlier scans, how far apart: a scene-coordinate pose model's window (`ScanWindow`) swept on a test
session, with the scans brought together by LiDAR odometry of the session (`--truth`: by its true poses).

Each frame's correspondences are computed once; every window in `--windows` (SCANS x METRES of path between
them; 1x0 is the single scan) is then solved for every frame, and the table gives, per window, the median and
90th-percentile position and orientation errors and the share within 2 m and 5 deg.

    .venv/bin/python benchmarks/pose_window.py --model var/scr/win-urban-9701/urban-9701 \\
        --sequence var/apr/urban-9701/02 --windows 1x0 2x1 5x1 5x10 4x15 5x15 [--truth] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from apr import odometry_drift, summary
from tqdm import tqdm

from lidarplace.localisation.odometry import lidar_odometry
from lidarplace.models.pose_common import place_descriptors
from lidarplace.models.pose_models import load_pose_model
from lidarplace.models.scene_coordinates import ScanWindow, prepare_scan, solve_window, window_frames
from lidarplace.scans.poses import travelled
from lidarplace.scans.sequence import open_sequence


def window_spec(text: str) -> tuple[int, float]:
    scans, _, spacing = text.partition("x")
    try:
        return int(scans), float(spacing)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SCANSxMETRES, e.g. 5x15, got {text!r}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, required=True, help="a scene-coordinate checkpoint folder")
    parser.add_argument("--sequence", type=Path, required=True, help="a test session of the model's map")
    parser.add_argument("--windows", type=window_spec, nargs="+", default=[(1, 0.0), (5, 15.0)])
    parser.add_argument("--truth", action="store_true", help="bring the scans together by the true poses")
    parser.add_argument("--out", type=Path, default=None, help="write the table as JSON here")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, sequence = load_pose_model(args.model), open_sequence(args.sequence)
    started = time.perf_counter()
    odometry = sequence.poses if args.truth else lidar_odometry(sequence)
    odometry_seconds = time.perf_counter() - started
    found = []
    for frame in tqdm(range(len(sequence)), desc="correspondences", unit="frame", disable=None):
        points = sequence.read(frame).points
        image, centroids, counts = prepare_scan(points[:, :3], model.config)
        place = place_descriptors([points], model.config)
        found.append(model.scan_correspondences(image, None if place is None else place[0], centroids, counts))
    path_m, rows = travelled(odometry), []
    for scans, spacing in args.windows:
        window = ScanWindow(scans, spacing) if scans > 1 else None
        poses = []
        for frame in range(len(sequence)):
            chosen = [frame] if window is None else window_frames(path_m, frame, window)
            newest_T_scans = np.linalg.inv(odometry[frame]) @ odometry[chosen]
            poses.append(solve_window([found[i] for i in chosen], newest_T_scans, model.config,
                                      np.random.default_rng(0)).poses[0])  # as a query's own RANSAC
        errors, _ = summary(np.stack(poses), sequence.poses)
        drift = 0.0 if window is None else odometry_drift(odometry, sequence.poses, window)
        rows.append({"scans": scans, "spacing_m": spacing, **errors, "odometry_worst_m": drift})
    print(f"{args.model} on {args.sequence}: {len(sequence)} frames, scans brought together by "
          f"{'the true poses' if args.truth else f'LiDAR odometry ({odometry_seconds:.0f} s)'}")
    print(f"{'window':>10} {'pos med':>8} {'pos p90':>8} {'ori med':>8} {'ori p90':>8} {'<=2m5d':>7} {'odo m':>6}")
    for row in rows:
        print(f"{row['scans']:>4}x{row['spacing_m']:<5g} {row['position_median_m']:8.2f} {row['position_p90_m']:8.2f} "
              f"{row['orientation_median_deg']:8.2f} {row['orientation_p90_deg']:8.2f} {row['within_2m_5deg']:7.2f} "
              f"{row['odometry_worst_m']:6.2f}")
    if args.out is not None:
        args.out.write_text(json.dumps({"model": str(args.model), "sequence": str(args.sequence),
                                        "truth": args.truth, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
