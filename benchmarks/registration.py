"""Registration speed and accuracy per method: milliseconds per candidate and the pose errors.

Each case registers a query scan (voxel-downsampled once, as `verify` does for a query) onto a place copy
(`place_scans.downsample`) from ScanContext's yaw, computed once outside the timing as the database's
re-ranking gives it:
- kitti08: KITTI 08 frame 720 onto frame 1500, the revisit of the tests (about 149 deg and 2.3 m; no ground
  truth pose, so the errors are against the tests' 149.0 deg and 2.3 m);
- kitti00: KITTI 00 frame 94 (121,618 points) onto frame 95, ground truth from poses_00.csv;
- known: KITTI 08 frame 1500 moved by a known transform (40 deg, (1.5, -0.8, 0.1) m) onto itself, as a test does.
Methods: small_gicp at its default voxels (2, 1 m) on each of `--threads` threads and at open3d's voxels (1, 0.5,
0.25 m: "fine"), open3d generalised ICP and point-to-plane (the former default); "later" is the default onto a
query's second and later candidates, whose sampled clouds `verify` builds once for all of them. Rounds alternate
the methods so that other load on the machine falls on all of them; a method's figure is its best round's median.
The ratio is against open3d point-to-plane in the same run. "starts" counts the registrations from ScanContext's
yaw turned by OFFSETS that still end at the truth.

    .venv/bin/python benchmarks/registration.py [--rounds 3] [--repeats 5] [--threads 1 2]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from lidarplace.localisation.place_scans import downsample
from lidarplace.localisation.verify import (
    VOXEL_SIZES,
    QueryRegistration,
    Registration,
    RegistrationConfig,
    register,
    scancontext_yaw,
    yaw_matrix,
)
from lidarplace.scans.io import read_scan
from lidarplace.scans.poses import camera_to_lidar_poses, from_rows, pose_errors, read_kitti_poses
from lidarplace.scans.preprocess import transform_points

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
# Tr (camera_T_velodyne) of KITTI odometry 00's calib.txt
KITTI_00_TR = from_rows(np.array([[
    4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
    -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
    9.999738645903e-01, 4.859485810390e-04, 8.142003271230e-03, -2.921968648686e-01]]))[0]
BASELINE = "point-to-plane"
LATER = "small-gicp later"
OFFSETS = (-30, -20, -10, 10, 20, 30)  # degrees


def cases() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray | None]]:
    """(name, raw query xyz, place copy, true place_T_query or None where the tests give yaw and distance)."""
    pair = REAL / "kitti08_pair"
    place08 = downsample(read_scan(pair / "001500.bin").xyz)
    lidar = camera_to_lidar_poses(read_kitti_poses(REAL / "kitti00" / "poses_00.csv")[[94, 95]], KITTI_00_TR)
    known = yaw_matrix(np.radians(40.0))
    known[:3, 3] = [1.5, -0.8, 0.1]
    return [
        ("kitti08", read_scan(pair / "000720.bin").xyz, place08, None),
        ("kitti00", read_scan(REAL / "kitti00" / "000094.bin").xyz,
         downsample(read_scan(REAL / "kitti00" / "000095.bin").xyz), np.linalg.inv(lidar[1]) @ lidar[0]),
        ("known", transform_points(place08, np.linalg.inv(known)), place08, known),
    ]


def errors(estimate: np.ndarray, truth: np.ndarray | None) -> tuple[float, float]:
    """Rotation error (deg) and translation error (m); without a truth, against the tests' 149.0 deg, 2.3 m."""
    if truth is None:
        yaw = np.degrees(np.arctan2(estimate[1, 0], estimate[0, 0]))
        return abs(yaw - 149.0), abs(np.linalg.norm(estimate[:3, 3]) - 2.3)
    position, rotation = pose_errors(estimate[None], truth[None])
    return float(np.degrees(rotation[0])), float(position[0])


def recovered(query: np.ndarray, place: np.ndarray, yaw: float, config: RegistrationConfig,
              truth: np.ndarray) -> int:
    """Of the starts OFFSETS away from ScanContext's yaw, how many end within 1 deg and 0.3 m of `truth`."""
    ends = [register(query, place, yaw + np.radians(offset), config).place_T_query for offset in OFFSETS]
    return sum(rotation < 1.0 and translation < 0.3 for rotation, translation in (errors(T, truth) for T in ends))


def timed(query: np.ndarray, place: np.ndarray, yaw: float, config: RegistrationConfig, later: bool) -> Registration:
    """One registration; with `later`, of a query whose sampled clouds an earlier candidate built."""
    registrar = QueryRegistration(query, config)
    if later:
        registrar.onto(place, yaw)
    return registrar.onto(place, yaw)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5, help="registrations per method in a round")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="small_gicp's threads, each a row")
    args = parser.parse_args()
    configs = {f"small-gicp x{threads}": RegistrationConfig(threads=threads) for threads in args.threads}
    configs |= {LATER: RegistrationConfig(),
                "small-gicp fine": RegistrationConfig(voxel_sizes=VOXEL_SIZES[BASELINE]),
                "open3d gicp": RegistrationConfig(method="gicp"),
                "open3d p-to-plane": RegistrationConfig(method=BASELINE)}
    print(f"threads: small_gicp as its row says (xN; fine: the default, {RegistrationConfig().threads}); open3d "
          f"OpenMP's default "
          f"({os.environ.get('OMP_NUM_THREADS') or os.cpu_count()}); load average {os.getloadavg()[0]:.1f} "
          "at the start")
    rows = []
    for name, raw, place, truth in cases():
        start = time.perf_counter()
        query = downsample(raw)
        downsampled_ms = 1e3 * (time.perf_counter() - start)
        yaw = scancontext_yaw(query, place)
        rounds = {label: [] for label in configs}
        last = {}
        for _ in range(args.rounds):
            for label, config in configs.items():
                results = [timed(query, place, yaw, config, label == LATER) for _ in range(args.repeats)]
                rounds[label].append(1e3 * float(np.median([r.seconds for r in results])))
                last[label] = results[-1]
        print(f"{name}: query {len(raw)} points -> {len(query)} in {downsampled_ms:.0f} ms (once per query), place "
              f"{len(place)}, ScanContext yaw {np.degrees(yaw):.1f} deg")
        for label, config in configs.items():
            reference = last["open3d p-to-plane"].place_T_query if truth is None else truth
            rows.append((name, label, config, min(rounds[label]), min(rounds["open3d p-to-plane"]), last[label],
                         truth, recovered(query, place, yaw, config, reference)))
    print(f"\n{'case':<8} {'method':<18} {'voxels':<14} {'ms':>6} {'ratio':>6} {'yaw deg':>8} {'rot err':>8} "
          f"{'t m':>6} {'t err':>6} {'fitness':>7} {'rmse':>6} {'starts':>6}")
    for name, label, config, ms, base, registration, truth, starts in rows:
        rotation, translation = errors(registration.place_T_query, truth)
        print(f"{name:<8} {label:<18} {'/'.join(f'{v:g}' for v in config.voxel_sizes):<14} {ms:6.1f} "
              f"{ms / base:6.2f} {np.degrees(registration.yaw):8.2f} {rotation:8.3f} {registration.translation:6.3f} "
              f"{translation:6.3f} {registration.fitness:7.3f} {registration.inlier_rmse:6.3f} "
              f"{starts:>3}/{len(OFFSETS)}")
    print(f"(ms: per candidate, median of {args.repeats}, best of {args.rounds} rounds; ratio: against open3d "
          f"point-to-plane; errors: rotation (deg) and translation (m) against the truth, for kitti08 against the "
          f"tests' 149.0 deg and 2.3 m; starts: of the starts {', '.join(f'{o:+d}' for o in OFFSETS)} deg from "
          f"ScanContext's yaw, those ending within 1 deg and 0.3 m of the truth (kitti08: of open3d "
          f"point-to-plane's pose); load average {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    main()
