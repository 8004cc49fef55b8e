"""bspr fine-tuned on a real drive, before and after: hku_1 by default.

The drive is cut in time at `--until` seconds: the frames before it (`lidarplace scan slice`) fine-tune the
bundled bspr weights (or `--init CHECKPOINT`, e.g. weights trained for a narrow field of view), alone or mixed
with the simulated worlds given by `--sim` (one-world batches, every world drawn equally often: with two
simulated worlds a third of the batches are real); the frames after it are the
queries, scored against every frame at least 30 s older under kitti-logg3d without its ignore band
(`ignore_radius=none`, `queries_from=UNTIL`), so that a wrong match counts as a false positive however small
the scene. The trainer validates on the same queries, so the last epoch is scored, not the best one.

`--fov-deg F` fine-tunes across that field of view (bspr's view option `fov_deg`; weights trained for a view keep
theirs without it). Rows: ScanContext (ring key by cosine, and re-ranked by its column-shift distance; with
`--fov-deg`, also with its sectors across that field of view), the bundled bspr weights, the `--init` ones if
given, and the fine-tuned ones (by cosine, and re-ranked by the match maps as a database query is; among the
cosine top 25, since the protocol's recall@25 needs that many); each also as a service query answers once a registration
verifies its pose: the places nearest that pose first (`benchmarks/accuracy.py --pose-ranked`).

    .venv/bin/python benchmarks/finetune.py --out var/finetune/hku --threads 1
    .venv/bin/python benchmarks/finetune.py --out var/finetune/hku-sim --threads 1 \
        --sim var/sim/train2/urban-41-hdl64 var/sim/train2/forest-62-hdl64
    .venv/bin/python benchmarks/finetune.py --out var/finetune/hku --checkpoint var/finetune/hku/run  # score only
    .venv/bin/python benchmarks/finetune.py --out var/finetune/hku-fov --threads 1 --init CHECKPOINT --fov-deg 70.4
"""

from __future__ import annotations

import argparse
import json
import time
from itertools import product
from pathlib import Path

import torch
from accuracy import Frames, cosine_search, pose_ranked_search

from lidarplace.evaluation.encoding import encode_sequence, encoder_search
from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.scoring import evaluate_within_sequence
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.models.encoder import get_encoder
from lidarplace.models.learned import BUNDLED, LearnedEncoder
from lidarplace.scans.sequence import open_sequence, slice_sequence
from lidarplace.training.config import TrainConfig
from lidarplace.training.loop import train

HKU = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "hku_1"

# The recipe of docs/encoders.md ("Fine-tuning on your own drive"): the bundled weights' branch losses at a tenth
# of their first learning rate, a negative radius that fits a room and no coarse losses (their 25 m positives
# hold the whole room); simulated worlds, when given, are drawn as often as the real drive.
RECIPE = dict(learning_rate=1e-4, steps_per_epoch=40, batch_size=16, branch_weight=1.0, negative_radius=5.0,
              coarse_weight=0.0)


def score(spec: str, checkpoint: Path | None, sequence, protocol, frames: Frames, **options) -> list[dict]:
    """`frames`: the sequence's clouds for registration, shared by the encoders."""
    encoder = get_encoder(spec, **({"checkpoint": str(checkpoint)} if checkpoint else {}), **options)
    vectors, payloads = encode_sequence(encoder, sequence, keep_payloads=encoder.reranks, progress=False)
    weights = str(checkpoint) if checkpoint else ("bundled" if isinstance(encoder, LearnedEncoder) else "-")
    fov = getattr(encoder, "fov_deg", 360.0)  # ScanContext's and bspr's field of view
    weights += f", {fov:g} deg" if fov < 360 else ""
    rows = []
    for rerank, by_pose in product((False, True) if encoder.reranks else (False,), (False, True)):
        search = encoder_search(encoder, (vectors, payloads), (vectors, payloads), RERANK_CANDIDATES) \
            if rerank else None
        if by_pose:
            search = pose_ranked_search(search or cosine_search(vectors, vectors), encoder if rerank else None,
                                        vectors, vectors, payloads, payloads, frames, frames)
        result = evaluate_within_sequence(vectors, sequence.poses, sequence.times, protocol, search)
        rows.append({"encoder": spec, "weights": weights, "rerank": rerank, "by_pose": by_pose,
                     "queries": result["num_queries"], "revisits": result["num_with_positive"],
                     "recall_at_1": result["recall_at_1"], "max_f1": result["max_f1"],
                     "precision": result["f1_precision"], "recall": result["f1_recall"]})
    return rows


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", type=Path, default=HKU, help="a real drive with poses and times")
    parser.add_argument("--until", type=float, default=70.0, help="seconds: train before, query after")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--sim", nargs="*", type=Path, default=[], help="simulate outputs mixed into training")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--checkpoint", type=Path, help="score these fine-tuned weights instead of training")
    parser.add_argument("--init", type=Path, default=BUNDLED / "bspr", help="bspr weights to fine-tune")
    parser.add_argument("--fov-deg", type=float, help="fine-tune across this field of view (bspr's fov_deg) and "
                        "also score ScanContext across it")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    sequence = open_sequence(args.sequence)
    checkpoint = args.checkpoint
    if checkpoint is None:
        before = args.out / "before"
        if not before.exists():
            print(json.dumps(slice_sequence(sequence, before, until=args.until, progress=True)))
        checkpoint = args.out / "run"
        start = time.perf_counter()
        view = {"fov_deg": args.fov_deg} if args.fov_deg else {}
        train(TrainConfig(encoder="bspr", init=args.init, preprocess=view, sequences=[before, *args.sim],
                          validation=[args.sequence], validation_queries_from=args.until, out=checkpoint,
                          epochs=args.epochs, balanced_worlds=bool(args.sim), cache=args.out / "cache", **RECIPE),
              log=print)
        print(f"training (or resuming) took {(time.perf_counter() - start) / 60:.1f} minutes")
    protocol = get_protocol("kitti-logg3d", {"ignore_radius": None, "queries_from": args.until})
    print(protocol.describe())
    frames = Frames([sequence], {})
    runs = [("scancontext", None, {}), *([("scancontext", None, {"fov_deg": args.fov_deg})] if args.fov_deg else []),
            ("bspr", None, {}), *([("bspr", args.init, {})] if args.init != BUNDLED / "bspr" else []),
            ("bspr", checkpoint, {})]
    rows = [row for spec, weights, options in runs
            for row in score(spec, weights, sequence, protocol, frames, **options)]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "finetune.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"\n{sequence.path.name}: queries after {args.until:g} s ({rows[0]['queries']} queries, "
          f"{rows[0]['revisits']} revisits)\n")
    print("| encoder | weights | ranked by | recall@1 % | max-F1 (P, R) |\n|---|---|---|---|---|")
    for row in rows:
        ranked = ("column-shift distance" if row["encoder"] == "scancontext" else "match maps") if row["rerank"] \
            else ("ring key, cosine" if row["encoder"] == "scancontext" else "cosine")
        ranked += ", nearest the verified pose" if row["by_pose"] else ""
        print(f"| {row['encoder']} | {row['weights']} | {ranked} | {100 * row['recall_at_1']:.1f} | "
              f"{row['max_f1']:.3f} ({row['precision']:.2f}, {row['recall']:.2f}) |")


if __name__ == "__main__":
    main()
