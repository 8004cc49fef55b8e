"""How many of the top places a query should register: the verified pose's recall against the time it costs.

A simulated world of two sessions; a database built from session 00 with the defaults (the default encoder,
re-ranked) keeping place scans, uncalibrated as a new user's is; every `--every`-th frame of session 01
located with each `--verify-top`, registering them all or stopping at the first that verifies (the default).
Prints, for each, the share of queries with a verified pose within 2 m and 5 deg (right), with a verified pose
farther off (wrong), the registrations a query and the median milliseconds of the verify step.

    .venv/bin/python benchmarks/verify_top.py --out var/bench/verify-top [--world urban] [--frames 200]
        [--every 2] [--verify-top 1 2 3 5] [--threads 2]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from lidarplace.index.build import build_database
from lidarplace.index.database import PlaceDatabase
from lidarplace.localisation.locate import LocaliseConfig, Localiser, database_encoder
from lidarplace.localisation.place_scans import keep_place_scans
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--world", default="urban")
    parser.add_argument("--sensor", default="hdl64")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--every", type=int, default=2)
    parser.add_argument("--verify-top", type=int, nargs="+", default=[1, 2, 3, 5])
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sim, db = args.out / "sim", args.out / "db"
    if not (sim / "world.json").is_file():
        simulate(args.world, args.seed, 2, args.frames, args.sensor, sim, progress=False)
    if not db.exists():
        build_database(sim / "00", db, get_encoder("bspr"))
        keep_place_scans(db, sim / "00")
    query = open_sequence(sim / "01")
    frames = list(range(0, len(query), args.every))
    print(f"{args.world}/{args.sensor} seed {args.seed}: {len(frames)} queries of session 01 against 00")
    print("| verify_top | registered | verified right % | verified wrong % | registrations a query | verify ms |")
    print("|---|---|---|---|---|---|")
    with PlaceDatabase.open(db) as database:
        encoder = database_encoder(database)
        for verify_top in args.verify_top:
            for register_all in (False, True):
                config = LocaliseConfig(top_n=max(5, verify_top), verify_top=verify_top, register_all=register_all)
                located = Localiser(database, encoder, config=config).locate_sequence(query, frames)
                right = [_right(answer.pose, query.poses[frame]) for answer, frame in zip(located, frames,
                                                                                          strict=True)
                         if answer.pose_source == "verified"]
                registrations = np.mean([len(answer.verification.candidates) for answer in located])
                ms = np.median([answer.timings_ms["verify"] for answer in located])
                print(f"| {verify_top} | {'all' if register_all else 'until one verifies'} | "
                      f"{100 * right.count(True) / len(frames):.1f} | {100 * right.count(False) / len(frames):.1f} | "
                      f"{registrations:.2f} | {ms:.1f} |")


def _right(pose: np.ndarray, truth: np.ndarray) -> bool:
    metres, radians = pose_errors(pose[None], truth[None])
    return bool(metres[0] <= 2.0 and np.degrees(radians[0]) <= 5.0)


if __name__ == "__main__":
    main()
