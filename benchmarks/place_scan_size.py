"""Place scan copies: bytes a place and registration accuracy for each candidate storage format.

A place copy is the place's scan within 80 m replaced by voxel means (`place_scans.downsample`); a format is a
voxel size and how the means are stored in the .npy (float32, float16, int16 centimetres). Each case registers a
raw query onto a place copy with the project's own path, `verify` (the query downsampled at the copy's voxel,
ScanContext's yaw, small_gicp at 2 and 1 m, uncalibrated verification), the copy stored and read back in the
format:
- sim: every 2nd query of session 01 of a simulated world onto the nearest place of session 00 (ground truth
  from the simulator; `lidarplace simulate --world urban --seed 21 --sessions 2 --frames 120 --sensor hdl64`);
- hku: the revisits of the Livox Avia run hku_1 (a frame within 3 m of one at least 30 s older) onto that
  nearest older frame (ground truth: the loop-closed SLAM poses);
- kitti00: KITTI 00 frames 94 and 95, 198 and 199, each onto the other (ground truth from poses_00.csv);
- kitti08: KITTI 08 frames 720 and 1500 (149 deg apart), each onto the other, no ground truth: the errors are
  against float32 at 0.25 m, the format of old databases.
A registration is right within RIGHT_M metres and RIGHT_DEG degrees of the truth.
Bytes are the .npy file's (header included), the median over the places of each set (the 120 places of sim's
session 00, the 314 of hku_1, the four KITTI 00 scans, the NCLT scan); "zlib" is the same array in
`np.savez_compressed`; the line after the table is the size of the files `PlaceScans` writes.

    .venv/bin/python benchmarks/place_scan_size.py --sim /tmp/ps/sim
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from registration import KITTI_00_TR, REAL  # noqa: E402

from lidarplace.index.database import Match  # noqa: E402
from lidarplace.index.store import Place  # noqa: E402
from lidarplace.localisation.place_scans import DEFAULT_VOXEL, FORMAT, PlaceScans, downsample  # noqa: E402
from lidarplace.localisation.verify import verify  # noqa: E402
from lidarplace.scans.io import read_scan  # noqa: E402
from lidarplace.scans.poses import camera_to_lidar_poses, pose_errors, read_kitti_poses  # noqa: E402
from lidarplace.scans.sequence import open_sequence  # noqa: E402

REFERENCE = "float32 0.25"
STORAGE = {
    "float32": (lambda means: means.astype(np.float32), lambda stored: stored),
    "float16": (lambda means: means.astype(np.float16), lambda stored: stored.astype(np.float32)),
    "int16-cm": (lambda means: np.round(means * 100.0).astype(np.int16),
                 lambda stored: stored.astype(np.float32) / 100.0),
}
RIGHT_M, RIGHT_DEG = 1.0, 5.0
FORMATS = ["float32 0.25", "float16 0.25", "int16-cm 0.25", "float32 0.4", "int16-cm 0.4", "float32 0.5",
           "int16-cm 0.5"]


@dataclass(frozen=True)
class Case:
    dataset: str
    query: np.ndarray  # raw xyz
    place: np.ndarray  # raw xyz
    truth: np.ndarray | None  # place_T_query


def npy_bytes(array: np.ndarray, compressed: bool = False) -> bytes:
    buffer = io.BytesIO()
    if compressed:
        np.savez_compressed(buffer, points=array)
    else:
        np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def load_ms(files: list[bytes]) -> float:
    """Median milliseconds to read a file back into an array."""
    seconds = []
    for data in files:
        start = time.perf_counter()
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
        if isinstance(loaded, np.lib.npyio.NpzFile):
            loaded = loaded["points"]
        seconds.append(time.perf_counter() - start)
    return 1e3 * float(np.median(seconds))


def stored(points: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The copy as the format stores it, and as it reads back (float32)."""
    storage, voxel = name.split()
    encode, decode = STORAGE[storage]
    kept = encode(downsample(points, float(voxel)))
    return kept, decode(kept)


class Copies:
    """What `verify` reads a place's copy from: one place, in one format."""

    def __init__(self, points: np.ndarray, voxel_size: float):
        self.points, self.voxel_size = points, voxel_size

    def load(self, place: Place) -> np.ndarray:
        return self.points


def nearest_older(poses: np.ndarray, times: np.ndarray, query: int, radius: float, gap: float) -> int | None:
    older = np.flatnonzero(times <= times[query] - gap)
    if not len(older):
        return None
    distances = np.linalg.norm(poses[older, :2, 3] - poses[query, :2, 3], axis=1)
    best = int(np.argmin(distances))
    return int(older[best]) if distances[best] <= radius else None


def cases(sim: Path) -> list[Case]:
    found = []
    places, queries = open_sequence(sim / "00"), open_sequence(sim / "01")
    for query in range(0, len(queries), 2):
        distances = np.linalg.norm(places.poses[:, :2, 3] - queries.poses[query, :2, 3], axis=1)
        place = int(np.argmin(distances))
        found.append(Case("sim", queries.read(query).xyz, places.read(place).xyz,
                          np.linalg.inv(places.poses[place]) @ queries.poses[query]))
    hku = open_sequence(REAL / "hku_1")
    for query in range(len(hku)):
        place = nearest_older(hku.poses, hku.times, query, 3.0, 30.0)
        if place is not None:
            found.append(Case("hku", hku.read(query).xyz, hku.read(place).xyz,
                              np.linalg.inv(hku.poses[place]) @ hku.poses[query]))
    lidar = camera_to_lidar_poses(read_kitti_poses(REAL / "kitti00" / "poses_00.csv"), KITTI_00_TR)
    for a, b in ((94, 95), (95, 94), (198, 199), (199, 198)):
        found.append(Case("kitti00", read_scan(REAL / "kitti00" / f"{a:06d}.bin").xyz,
                          read_scan(REAL / "kitti00" / f"{b:06d}.bin").xyz, np.linalg.inv(lidar[b]) @ lidar[a]))
    for a, b in ((720, 1500), (1500, 720)):
        found.append(Case("kitti08", read_scan(REAL / "kitti08_pair" / f"{a:06d}.bin").xyz,
                          read_scan(REAL / "kitti08_pair" / f"{b:06d}.bin").xyz, None))
    return found


def place_clouds(sim: Path) -> dict[str, list[np.ndarray]]:
    """The raw xyz of each set's places, for the bytes a place."""
    places = open_sequence(sim / "00")
    hku = open_sequence(REAL / "hku_1")
    return {
        "sim": [places.read(frame).xyz for frame in range(len(places))],
        "hku": [hku.read(frame).xyz for frame in range(len(hku))],
        "kitti00": [read_scan(path).xyz for path in sorted((REAL / "kitti00").glob("*.bin"))],
        "nclt": [read_scan(path).xyz for path in sorted((REAL / "nclt").glob("*.bin"))],
    }


def registered(case: Case, name: str) -> tuple[np.ndarray, bool]:
    """place_T_query and whether it verified, the copy in format `name`."""
    _, points = stored(case.place, name)
    place = Place(session="p", frame=0, vector=np.zeros(1, np.float32))
    verification = verify(case.query, [Match(place, 1.0, 0.0)], Copies(points, float(name.split()[1])))
    candidate = verification.candidates[0]
    return candidate.registration.place_T_query, candidate.verified


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sim", type=Path, required=True, help="a simulated world's folder with sessions 00 and 01")
    args = parser.parse_args()

    clouds = place_clouds(args.sim)
    print("KB a place (median; zlib: np.savez_compressed of the same array); ms to read one of sim's back")
    print(f"{'format':<15}" + "".join(f"{name:>10}{'zlib':>7}" for name in clouds) + f"{'ratio':>7}{'ms':>6}"
          f"{'zlib ms':>8}")
    sizes = {}
    for name in FORMATS:
        row, files = {}, {}
        for dataset, points in clouds.items():
            kept = [stored(cloud, name)[0] for cloud in points]
            files[dataset] = ([npy_bytes(a) for a in kept], [npy_bytes(a, True) for a in kept])
            row[dataset] = [np.median([len(data) for data in group]) for group in files[dataset]]
        sizes[name] = row
        ratio = row["sim"][0] / sizes[REFERENCE]["sim"][0]
        print(f"{name:<15}" + "".join(f"{plain / 1e3:>10.1f}{packed / 1e3:>7.1f}" for plain, packed in row.values())
              + f"{ratio:>7.2f}" + "".join(f"{load_ms(group):>{width}.2f}"
                                          for group, width in zip(files["sim"], (6, 8), strict=True)))

    with tempfile.TemporaryDirectory() as folder:
        copies = PlaceScans(folder)
        for dataset, points in clouds.items():
            for frame, cloud in enumerate(points):
                copies.save(dataset, frame, cloud)
        files = {dataset: np.median([path.stat().st_size for path in (copies.folder / dataset).iterdir()])
                 for dataset in clouds}
    print(f"as PlaceScans stores a copy ({FORMAT} at {DEFAULT_VOXEL} m, zlib): "
          + ", ".join(f"{dataset} {size / 1e3:.1f} KB" for dataset, size in files.items()))

    found = cases(args.sim)
    results = {name: [registered(case, name) for case in found] for name in FORMATS}
    print(f"\nregistration: right (within {RIGHT_M} m and {RIGHT_DEG} deg of the truth), verified, verified but "
          "wrong, median position error of the right ones (cm), largest change from float32 0.25 where both are "
          "right (cm)")
    datasets = list(dict.fromkeys(case.dataset for case in found))
    print(f"{'format':<15}" + "".join(f"{f'{d} ({sum(c.dataset == d for c in found)})':>30}" for d in datasets))
    for name in FORMATS:
        cells = []
        for dataset in datasets:
            picked = [i for i, case in enumerate(found) if case.dataset == dataset]
            estimates = np.stack([results[name][i][0] for i in picked])
            reference = np.stack([results[REFERENCE][i][0] for i in picked])
            truth = np.stack([found[i].truth if found[i].truth is not None else reference[k]
                              for k, i in enumerate(picked)])
            position, rotation = pose_errors(estimates, truth)
            right = (position <= RIGHT_M) & (rotation <= np.radians(RIGHT_DEG))
            verified = np.array([results[name][i][1] for i in picked])
            both = right & (pose_errors(reference, truth)[0] <= RIGHT_M)
            change = pose_errors(estimates[both], reference[both])[0].max() if both.any() else np.nan
            median = np.median(position[right]) if right.any() else np.nan
            cells.append(f"{right.mean():>5.2f} {verified.mean():>5.2f} {int((verified & ~right).sum()):>3d}"
                         f" {100 * median:>5.1f} {100 * change:>6.1f}")
        print(f"{name:<15}" + "".join(f"{cell:>30}" for cell in cells))

if __name__ == "__main__":
    main()
