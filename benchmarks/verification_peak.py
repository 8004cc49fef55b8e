"""How fitness and peak (`lidarplace.index.verify`) tell right alignments from wrong places, per sensor.

Each world's sessions are driven one after the other (as `benchmarks/accuracy.py` does); every `--every`-th
frame with at least 5 frames 30 s older is a query, registered onto its two best bspr candidates among those
frames (cosine candidates re-ranked by the match maps, the re-ranker's yaw) and onto the best by cosine of
those more than 20 m away. An alignment is right when the query's pose it gives is within 1 m and 5 deg of the
truth. Per world: the right and wrong alignments, the 0/5/50/95/100th percentiles of their fitness and peak,
and the share the uncalibrated rule verifies (`Calibration().confidence`: fitness or peak) and the share
fitness alone would (fitness >= UNCALIBRATED_FITNESS).

    .venv/bin/python benchmarks/verification_peak.py --worlds var/sim/val3/* [--every 4] [--threads 1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from accuracy import Frames, Ranker, one_after_the_other, sessions_of

from lidarplace.evaluation.encoding import encoder_search
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.index.verify import UNCALIBRATED_FITNESS, Calibration, register
from lidarplace.scans.poses import pose_errors

FAR_M, RIGHT_M, RIGHT_DEG = 20.0, 1.0, 5.0
UNCALIBRATED = Calibration()


def alignments(world: Path, ranker: Ranker, every: int) -> tuple[np.ndarray, ...]:
    """(fitness, peak, verified uncalibrated, right) of every registration of the world's queries."""
    sequences = sessions_of(world)
    encoded = [ranker.encode(sequence) for sequence in sequences]
    times = np.concatenate(one_after_the_other(sequences))
    poses = np.concatenate([sequence.poses for sequence in sequences])
    vectors, payloads = np.concatenate([v for v, _ in encoded]), np.concatenate([p for _, p in encoded])
    search = encoder_search(ranker.encoder, (vectors, payloads), (vectors, payloads), RERANK_CANDIDATES)
    frames = Frames(sequences, {})
    found = []
    for query in range(0, len(poses), every):
        older = int(np.searchsorted(times, times[query] - 30.0, side="right"))
        if older < 5:
            continue
        best = search(query, np.arange(older), 2)[0]
        yaws = list(ranker.encoder.rerank(payloads[query], payloads[best]).yaws)
        far = np.flatnonzero(np.linalg.norm(poses[:older, :2, 3] - poses[query, :2, 3], axis=1) > FAR_M)
        places = [*best, *far[np.argsort(-(vectors[far] @ vectors[query]))[:1]]]
        for place, yaw in zip(places, yaws + [None] * (len(places) - 2), strict=True):
            registration = register(frames.cloud(query), frames.cloud(place), yaw)
            position, rotation = pose_errors((poses[place] @ registration.place_T_query)[None], poses[query][None])
            verified = UNCALIBRATED.confidence(registration, 0.0) >= UNCALIBRATED.confidence_threshold
            found.append((registration.fitness, registration.peak, verified,
                          position[0] <= RIGHT_M and np.degrees(rotation[0]) <= RIGHT_DEG))
    fitness, peak, verified, right = np.array(found).T
    return fitness, peak, verified.astype(bool), right.astype(bool)


def spread(values: np.ndarray) -> str:
    return " / ".join(f"{v:.2f}" for v in np.percentile(values, [0, 5, 50, 95, 100])) if len(values) else "-"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, nargs="+", required=True, help="`lidarplace simulate` outputs")
    parser.add_argument("--every", type=int, default=4, help="every how many frames a query")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ranker = Ranker("bspr")
    print("| world | alignments | fitness 0/5/50/95/100th % | peak 0/5/50/95/100th % | verified with the peak | "
          "by fitness alone |\n|---|---|---|---|---|---|")
    for world in args.worlds:
        fitness, peak, verified, right = alignments(world, ranker, args.every)
        for name, chosen in (("right", right), ("wrong", ~right)):
            print(f"| {world.name} | {name}: {chosen.sum()} | {spread(fitness[chosen])} | {spread(peak[chosen])} | "
                  f"{verified[chosen].mean():.1%} | {(fitness[chosen] >= UNCALIBRATED_FITNESS).mean():.1%} |",
                  flush=True)


if __name__ == "__main__":
    main()
