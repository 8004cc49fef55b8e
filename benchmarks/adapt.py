"""`lidarplace adapt` on the start of a drive, scored on the rest of it: what a user gets from one command.

The drive is cut at `--until` seconds (`lidarplace scan slice`); `adapt` sees only the frames before the cut
and decides on its own (sensor, radii, its own check part, early stop, bundled or adapted, ranking). The frames
after the cut are the queries, scored against every older frame under kitti-logg3d without its ignore band
(`--exclusion` seconds, default 30), rows as in `benchmarks/finetune.py`: ScanContext and the bundled bspr weights,
all around and (for a narrow sensor) across its view, and adapt's checkpoint where it returned one. Prints adapt's
JSON line, its minutes, the table and a verdict: what adapt answered (weights, view and ranking) against the
defaults (`lidarplace build` with no options: the bundled weights all around, re-ranked).

    .venv/bin/python benchmarks/adapt.py --sequence ../shared/data/real/hku_1 --until 70 --out var/adapt/hku
    .venv/bin/python benchmarks/adapt.py --sequence var/sim/heldout4/urban-8001-hdl64/00 --until 200 \
        --out var/adapt/urban-8001
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from accuracy import Frames
from finetune import score

from lidarplace.models.allocator import keep_freed_memory
from lidarplace.scans.sensor_inference import infer_sensor
from lidarplace.scans.sensors import get_sensor
from lidarplace.scans.sequence import open_sequence, slice_sequence
from lidarplace.training.adapt import AdaptConfig, AdaptError, adapt, check_protocol


def main() -> None:
    keep_freed_memory()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", type=Path, required=True, help="a drive with poses and times")
    parser.add_argument("--until", type=float, required=True, help="seconds: adapt before, query after")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--exclusion", type=float, default=30.0, help="time exclusion (s) of the scoring")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sequence = open_sequence(args.sequence)
    before = args.out / "before"
    if not (before / "poses.txt").is_file():
        slice_sequence(sequence, before, until=args.until)
    started = time.perf_counter()
    try:
        result = adapt([before], args.out / "adapt", AdaptConfig(), log=lambda line: None)
    except AdaptError as error:
        result = {"refused": str(error), "checkpoint": None, "ranking": "match-map"}
    minutes = (time.perf_counter() - started) / 60
    print(json.dumps(result))
    print(f"adapt took {minutes:.1f} minutes")
    protocol = check_protocol(args.until, args.exclusion)
    print(protocol.describe())
    fov = get_sensor(infer_sensor(sequence)).horizontal_fov_deg
    views = [{}, {"fov_deg": fov}] if fov < 360 else [{}]
    frames = Frames([sequence], {})
    checkpoint = Path(result["checkpoint"]) if result["checkpoint"] else None
    rows = [row for view in views for spec in ("scancontext", "bspr")
            for row in score(spec, None, sequence, protocol, frames, **view) if not row["by_pose"]]
    if checkpoint is not None:
        rows += [row for row in score("bspr", checkpoint, sequence, protocol, frames) if not row["by_pose"]]
    print(f"\n{sequence.path.name} after {args.until:g} s: {rows[0]['queries']} queries, {rows[0]['revisits']} "
          "revisits\n")
    print("| encoder | weights | ranked by | recall@1 % | max-F1 |\n|---|---|---|---|---|")
    for row in rows:
        ranked = ("column-shift distance" if row["encoder"] == "scancontext" else "match maps") if row["rerank"] \
            else ("ring key, cosine" if row["encoder"] == "scancontext" else "cosine")
        print(f"| {row['encoder']} | {row['weights']} | {ranked} | {100 * row['recall_at_1']:.1f} | "
              f"{row['max_f1']:.3f} |")
    reranked = result.get("ranking", "match-map") == "match-map"
    bundled_view = result.get("encoder_options", {}).get("fov_deg")
    answered = [row for row in rows if row["encoder"] == "bspr" and row["rerank"] == reranked and (
        row["weights"].startswith(str(checkpoint)) if checkpoint else
        row["weights"] == ("bundled" if bundled_view is None else f"bundled, {bundled_view:g} deg"))][0]
    default = [row for row in rows if row["encoder"] == "bspr" and row["weights"] == "bundled" and row["rerank"]][0]
    scancontext = max((row for row in rows if row["encoder"] == "scancontext"), key=lambda row: row["recall_at_1"])
    worse = answered["recall_at_1"] < default["recall_at_1"] or answered["max_f1"] < default["max_f1"]
    print(f"\nadapt's answer ({answered['weights']}, {'match maps' if reranked else 'cosine'}): recall@1 "
          f"{100 * answered['recall_at_1']:.1f}%, max-F1 {answered['max_f1']:.3f}; the defaults (bundled, all around, "
          f"re-ranked): {100 * default['recall_at_1']:.1f}%, {default['max_f1']:.3f}: "
          f"{'WORSE' if worse else 'not worse'}; ScanContext's best recall@1 {100 * scancontext['recall_at_1']:.1f}%, "
          f"best max-F1 {max(row['max_f1'] for row in rows if row['encoder'] == 'scancontext'):.3f}")
    (args.out / "adapt_benchmark.json").write_text(json.dumps({"adapt": result, "minutes": minutes, "rows": rows},
                                                              indent=2) + "\n")


if __name__ == "__main__":
    main()
