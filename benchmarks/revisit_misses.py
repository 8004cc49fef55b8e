"""Where an encoder's top-1 lands for each kind of revisit: within the 3 m of a positive, on the same stretch of
road a few metres past it, or elsewhere.

Session 00 of each world is the database and every frame of session 02 a query; a query counts where a
database frame lies within 3 m (kitti-logg3d's positive radius) and takes its kind from
`lidarplace.scans.synthetic.classify_revisits` (same direction, lateral: 2-4 m across, opposite). The top-1
is ranked as a database query ranks it (`benchmarks/accuracy.py`'s `Ranker`: RERANK_CANDIDATES cosine
candidates re-ranked where the encoder re-ranks). Per world, encoder and kind: the queries, and the shares of
top-1 within 3 m (a hit), 3-6 m away (the right place, the wrong frame of it), 6-20 m (nearby: kitti-logg3d's
ignore band) and beyond 20 m (another place), and the share with a frame within 3 m among the RERANK_CANDIDATES
candidates at all (what re-ordering those candidates, for instance by a registered pose, could reach).

    .venv/bin/python benchmarks/revisit_misses.py --worlds var/apr/urban-9701 var/apr/campus-9702 \\
        var/apr/forest-9703 [--encoders bspr scancontext logpr] [--threads 1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from accuracy import Ranker
from scipy.spatial import cKDTree

from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import KINDS, classify_revisits

POSITIVE_M, SAME_PLACE_M, IGNORED_M = 3.0, 6.0, 20.0  # kitti-logg3d ignores 3-20 m


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, nargs="+", required=True, help="`lidarplace simulate` outputs")
    parser.add_argument("--encoders", nargs="+", default=["bspr", "scancontext"])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"| world | encoder | kind | queries with a positive | top-1 within {POSITIVE_M:g} m | "
          f"{POSITIVE_M:g}-{SAME_PLACE_M:g} m | {SAME_PLACE_M:g}-{IGNORED_M:g} m | beyond {IGNORED_M:g} m | "
          f"within {POSITIVE_M:g} m among the {RERANK_CANDIDATES} candidates |")
    print("|---|---|---|---|---|---|---|---|---|")
    for world in args.worlds:
        database, queries = open_sequence(world / "00"), open_sequence(world / "02")
        kinds = classify_revisits([database.poses, queries.poses], [database.times, queries.times + 1e6])[1]
        nearest = cKDTree(database.poses[:, :2, 3]).query(queries.poses[:, :2, 3])[0]
        for spec in args.encoders:
            ranker = Ranker(spec)
            stored, asked = ranker.encode(database), ranker.encode(queries)
            search = ranker.search(asked, stored)
            scores = asked[0] @ stored[0].T
            for kind in ("same", "lateral", "opposite"):
                chosen = np.flatnonzero((kinds == KINDS.index(kind)) & (nearest <= POSITIVE_M))
                if not len(chosen):
                    continue
                every = np.arange(len(database))
                found = [search(q, every, RERANK_CANDIDATES)[0] if search is not None
                         else np.argsort(-scores[q])[:RERANK_CANDIDATES] for q in chosen]
                offsets = [np.linalg.norm(database.poses[ids, :2, 3] - queries.poses[q, :2, 3], axis=1)
                           for ids, q in zip(found, chosen, strict=True)]
                off = np.array([offset[0] for offset in offsets])
                among = np.mean([offset.min() <= POSITIVE_M for offset in offsets])
                bands = (off <= POSITIVE_M, (off > POSITIVE_M) & (off <= SAME_PLACE_M),
                         (off > SAME_PLACE_M) & (off <= IGNORED_M), off > IGNORED_M)
                print(f"| {world.name} | {spec} | {kind} | {len(chosen)} | "
                      + " | ".join(f"{band.mean():.0%}" for band in bands) + f" | {among:.0%} |", flush=True)


if __name__ == "__main__":
    main()
