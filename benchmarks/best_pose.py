"""The best pose of a query on simulated worlds, as a new user gets it: the README's commands, defaults only.

For each world (TYPE:SEED:SENSOR): `lidarplace simulate` 3 sessions of `--frames`, `build` session 00 (place
scans kept by default), `train-pose --sequences 00 --validation 01 --db` (the default budget), then
`evaluate-pose` on every frame of session 02. Session 02 drives the map's roads in its other lane and turned
around (docs/synthetic.md); the table counts its frames by the simulator's revisit kinds against session 00, so
that the lanes beside the training drive are seen to be driven both ways. Steps already done (a world simulated,
a database built, a model trained) are kept, so a rerun resumes.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/best_pose.py --out var/p44 \\
        --worlds urban:9971:vlp16 campus:9972:hdl64 forest:9973:os1-64
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import KINDS, classify_revisits

LIDARPLACE = str(Path(sys.executable).parent / "lidarplace")


def run(*arguments: str) -> dict:
    """One `lidarplace` command; its JSON line."""
    done = subprocess.run([LIDARPLACE, *arguments], check=True, stdout=subprocess.PIPE, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def lanes(map_sequence, query_sequence) -> dict:
    """The query session's frames by the simulator's revisit kinds against the map session alone
    (`classify_revisits`): the lane beside driven the same way (lateral), turned around (opposite), none within
    4 m (off the map)."""
    labels = classify_revisits([map_sequence.poses, query_sequence.poses], [map_sequence.times, query_sequence.times],
                               time_gap=np.inf)[1]
    return {"frames": len(labels), "off_map": int((labels == 0).sum()),
            "beside_same_way": int((labels == KINDS.index("lateral")).sum()),
            "turned": int((labels == KINDS.index("opposite")).sum())}


def world(spec: str, out: Path, frames: int) -> dict:
    kind, seed, sensor = spec.split(":")
    folder = out / f"{kind}-{seed}-{sensor}"
    sim, db, pose = folder / "sim", folder / "db", folder / "pose"
    if not (sim / "world.json").is_file():
        run("simulate", "--world", kind, "--seed", seed, "--sessions", "3", "--frames", str(frames), "--sensor",
            sensor, "--out", str(sim))
    if not (db / "manifest.json").is_file():
        run("build", "--sequence", str(sim / "00"), "--db", str(db), "--encoder", "bspr")
    if not (pose / "scr.json").is_file():
        run("train-pose", "--sequences", str(sim / "00"), "--validation", str(sim / "01"), "--out", str(pose),
            "--db", str(db))
    report = run("evaluate-pose", "--db", str(db), "--sequence", str(sim / "02"), "--out", str(folder / "eval"))
    methods = json.loads(Path(report["report"]).read_text())["methods"]
    return {"world": folder.name, **lanes(open_sequence(sim / "00"), open_sequence(sim / "02")),
            "methods": methods}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--worlds", nargs="+", required=True, help="TYPE:SEED:SENSOR, e.g. urban:9971:vlp16")
    parser.add_argument("--frames", type=int, default=300)
    args = parser.parse_args()
    rows = [world(spec, args.out, args.frames) for spec in args.worlds]
    print("| world | frames (lateral / opposite revisits of 00) | best within 2 m, 5 deg | best from "
          "registration | confidence >= 0.9: frames, right | map-free within 2 m, 5 deg | map-free p90 |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        best, apr, verified = row["methods"]["best"], row["methods"].get("apr"), row["methods"]["verified"]
        free = "-" if apr is None else f"{100 * apr['right']:.1f}% | {apr['all']['position_p90_m']:.2f} m"
        print(f"| {row['world']} | {row['frames']} ({row['beside_same_way']} / {row['turned']}; "
              f"{row['off_map']} off the map) | {100 * best['right']:.1f}% | {100 * verified['coverage']:.1f}% | "
              f"{100 * best['confident']['share']:.1f}%, {100 * best['confident']['right']:.1f}% | {free} |")
    print(json.dumps([{key: value for key, value in row.items() if key != "methods"} for row in rows]))


if __name__ == "__main__":
    main()
