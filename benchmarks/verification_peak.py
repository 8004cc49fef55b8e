"""How fitness and peak (`lidarplace.localisation.verify`) tell right alignments from wrong places, per sensor.

Each world's sessions are driven one after the other (as `benchmarks/accuracy.py` does); every `--every`-th
frame with at least 5 frames 30 s older is a query, registered onto its two best bspr candidates among those
frames (cosine candidates re-ranked by the match maps, the re-ranker's yaw) and onto the best by cosine of
those more than 20 m away. An alignment is right when the query's pose it gives is within 1 m and 5 deg of the
truth. Per world: the right and wrong alignments, the 0/5/50/95/100th percentiles of their fitness and peak,
the share the uncalibrated rule verifies (`uncalibrated_confidence`: fitness or peak), the share fitness
alone would (fitness >= UNCALIBRATED_FITNESS), and how well fitness can separate them at all: the largest share
of right alignments some fitness threshold accepts while it accepts at most 2% of the wrong ones.

`--fov-deg` (a sensor that sees only ahead) scores every alignment a second time on the query points it puts
inside the place's view (`in_view` in the place's frame), the rows marked "in view".

    .venv/bin/python benchmarks/verification_peak.py --worlds var/sim/val3/* [--every 4] [--threads 1] \
        [--fov-deg 70.4]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from accuracy import Frames, Ranker, one_after_the_other, sessions_of

from lidarplace.evaluation.encoding import encoder_search
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.localisation.verify import (
    UNCALIBRATED_FITNESS,
    Calibration,
    RegistrationConfig,
    register,
    registration_quality,
    uncalibrated_confidence,
)
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.preprocess import transform_points
from lidarplace.scans.projections import in_view

FAR_M, RIGHT_M, RIGHT_DEG = 20.0, 1.0, 5.0
MOST_WRONG = 0.02  # the share of wrong alignments a separating fitness threshold may accept


def verified(fitness: float, peak: float) -> bool:
    return uncalibrated_confidence(fitness, peak) >= Calibration().confidence_threshold


def within_view(query: np.ndarray, place: np.ndarray, place_T_query: np.ndarray, fov_deg: float
                ) -> tuple[float, float]:
    """Fitness and peak on the query points that place_T_query puts inside the place's view."""
    inside = in_view(transform_points(query, place_T_query), fov_deg)
    fitness, _, _, peak = registration_quality(query[inside], place, place_T_query,
                                              RegistrationConfig().fitness_distance)
    return fitness, peak


def alignments(world: Path, ranker: Ranker, every: int, fov_deg: float | None) -> dict[str, np.ndarray]:
    """Fitness, peak, verified uncalibrated and right of every registration of the world's queries (and the
    fitness, peak and verified in view where `fov_deg` is given)."""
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
            row = {"fitness": registration.fitness, "peak": registration.peak,
                   "verified": verified(registration.fitness, registration.peak),
                   "right": position[0] <= RIGHT_M and np.degrees(rotation[0]) <= RIGHT_DEG}
            if fov_deg is not None:
                fitness, peak = within_view(frames.cloud(query), frames.cloud(place), registration.place_T_query,
                                            fov_deg)
                row |= {"fitness in view": fitness, "peak in view": peak, "verified in view": verified(fitness, peak)}
            found.append(row)
    return {key: np.array([row[key] for row in found]) for key in found[0]}


def separable(fitness: np.ndarray, right: np.ndarray) -> float:
    """The largest share of right alignments a fitness threshold accepts while accepting at most MOST_WRONG of
    the wrong ones."""
    wrong = np.sort(fitness[~right])
    lowest = wrong[-int(np.floor(MOST_WRONG * len(wrong))) - 1] if len(wrong) else -np.inf
    return float(np.mean(fitness[right] > lowest)) if right.any() else 0.0


def spread(values: np.ndarray) -> str:
    return " / ".join(f"{v:.2f}" for v in np.percentile(values, [0, 5, 50, 95, 100])) if len(values) else "-"


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, nargs="+", required=True, help="`lidarplace simulate` outputs")
    parser.add_argument("--every", type=int, default=4, help="every how many frames a query")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--fov-deg", type=float, help="the sensor's horizontal field of view: score in view too")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    ranker = Ranker("bspr")
    print("| world | alignments | fitness 0/5/50/95/100th % | peak 0/5/50/95/100th % | verified with the peak | "
          f"by fitness alone | right a fitness threshold accepts at <= {MOST_WRONG:.0%} wrong |\n"
          "|---|---|---|---|---|---|---|")
    for world in args.worlds:
        found = alignments(world, ranker, args.every, args.fov_deg)
        right = found["right"].astype(bool)
        for scored in ("", " in view")[:1 if args.fov_deg is None else 2]:
            fitness, peak, accepted = found["fitness" + scored], found["peak" + scored], found["verified" + scored]
            for name, chosen in (("right", right), ("wrong", ~right)):
                split = f"{separable(fitness, right):.1%}" if name == "right" else ""
                print(f"| {world.name} | {name}{scored}: {chosen.sum()} | {spread(fitness[chosen])} | "
                      f"{spread(peak[chosen])} | {accepted[chosen].mean():.1%} | "
                      f"{(fitness[chosen] >= UNCALIBRATED_FITNESS).mean():.1%} | {split} |", flush=True)


if __name__ == "__main__":
    main()
