"""Place-recognition accuracy of the encoders on simulated worlds under kitti-logg3d and pnv, and on hku_1.

Worlds come from one of two places:
- `--worlds FOLDER...`: `lidarplace simulate` outputs, for instance the held-out worlds of docs/encoders.md,
  whose seeds no training run saw;
- otherwise they are simulated here (urban, campus and forest, two sessions of `--frames` each, cached
  under `--work`) and, unless `--once`, the whole table is computed a second time from a fresh simulation
  and compared.

Per world and encoder:
- `kitti-logg3d`: the sessions driven one after the other (an hour apart) as one sequence; top-1 only
  (num_recall=1): recall@1, max-F1, and recall@1 of the revisit queries of each kind (same direction,
  opposite, lateral offset) as `lidarplace.scans.synthetic.classify_revisits` labels them;
- `pnv`: every ordered pair of sessions: recall@1 and recall@1% averaged over the pairs, recall@1 per
  kind (the kind of each query frame relative to the database session), and recall@1 by the query's
  distance to the nearest database frame (DISTANCE_BANDS: a query beyond 4 m is no revisit of any kind,
  for instance one past the end of the database's drive, yet pnv counts it when a frame lies within 25 m).
An encoder that re-ranks ranks as a database query does: its RERANK_CANDIDATES cosine candidates re-ranked by
its own distance (`scancontext`: the column-shift distance, as its reference; `bspr`: its match maps);
`ringkey` is ScanContext's ring key alone by cosine, and `logpr` ranks by cosine. An encoder is NAME
(bundled weights) or NAME=CHECKPOINT_FOLDER, either followed by encoder options, e.g. `scancontext,fov_deg=70.4`.

`--pose-ranked` adds a row for each encoder that ranks as the service's query does once it registers: its
LOCATE_K best places, the first `--verify-top` of them registered onto the query in order until one verifies
(default: a query's) by `lidarplace.localisation.verify`, uncalibrated as in
a database no one has calibrated, and where one verifies, the places nearest its pose among those and the ones
around it (`lidarplace.localisation.locate`); a query's score stays its best descriptor distance.

    .venv/bin/python benchmarks/accuracy.py --worlds var/sim/heldout/* --encoders scancontext bspr logpr --hku
    .venv/bin/python benchmarks/accuracy.py --frames 300 --encoders scancontext ringkey --hku
    .venv/bin/python benchmarks/accuracy.py --worlds var/sim/heldout4/* var/sim/heldout3/* --encoders bspr \
        --pose-ranked
"""

from __future__ import annotations

import argparse
import copy
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from lidarplace.clients.options import encoder_spec
from lidarplace.evaluation.encoding import encode_sequence, encoder_search
from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.retrieval import cosine_top_k
from lidarplace.evaluation.scoring import Session, evaluate_session_pairs, evaluate_within_sequence
from lidarplace.index.database import RERANK_CANDIDATES, Match
from lidarplace.index.store import Place
from lidarplace.localisation.locate import DEFAULT_VERIFY_TOP, LocaliseConfig, nearest_first
from lidarplace.localisation.place_scans import DEFAULT_VOXEL, downsample
from lidarplace.localisation.verify import verify
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import KINDS, classify_revisits
from lidarplace.scans.synthetic.generate import simulate

HKU = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "hku_1"
WORLDS = ("urban", "campus", "forest")
LOOP_CLOSURE = get_protocol("kitti-logg3d", {"num_recall": 1})
PLACES = get_protocol("pnv")
BREAK = 3600.0
SHOWN_KINDS = ("same", "opposite", "lateral")
DISTANCE_BANDS = (4.0, 10.0)  # metres: bands 0-4, 4-10 and 10-25 (pnv's positive radius)
LOCALISE = LocaliseConfig()
LOCATE_K, LOCATE_VERIFY_TOP = LOCALISE.top_n, DEFAULT_VERIFY_TOP  # a query's defaults


class Ranker:
    """An encoder, whether it re-ranks candidates with its payloads, and whether it orders them by the verified
    pose. Encodings are kept, so a pose-ranked twin (`pose_ranked()`) costs only its registrations."""

    def __init__(self, spec: str):
        name, options = encoder_spec(spec)
        self.spec = spec
        self.encoder = get_encoder("scancontext" if name == "ringkey" else name, **options)
        self.reranks = self.encoder.reranks and name != "ringkey"
        self.verify_top = None  # places registered a query where it ranks by the verified pose
        self._encoded = {}

    @property
    def by_pose(self) -> bool:
        return self.verify_top is not None

    def pose_ranked(self, verify_top: int) -> Ranker:
        twin = copy.copy(self)
        twin.spec, twin.verify_top = f"{self.spec}, nearest the verified pose", verify_top
        return twin

    def encode(self, sequence):
        if sequence.path not in self._encoded:
            self._encoded[sequence.path] = encode_sequence(self.encoder, sequence, keep_payloads=self.reranks,
                                                           progress=False)
        return self._encoded[sequence.path]

    def search(self, query, database, query_frames: Frames | None = None, db_frames: Frames | None = None):
        """Search rows of `query` (vectors, payloads) in `database`'s; pose-ranked, their frames' clouds and poses."""
        search = encoder_search(self.encoder, query, database, RERANK_CANDIDATES) if self.reranks else None
        if not self.by_pose:
            return search
        return pose_ranked_search(search or cosine_search(query[0], database[0]),
                                  self.encoder if self.reranks else None, query[0], database[0], query[1],
                                  database[1], query_frames, db_frames, self.verify_top)


def cosine_search(queries: np.ndarray, database: np.ndarray):
    def search(row: int, allowed: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        ids, distances = cosine_top_k(queries[row:row + 1], database, min(k, len(allowed)), np.array([len(allowed)]))
        return ids[0], distances[0]

    return search


class Frames:
    """The downsampled clouds (as place scans keep them) and poses of the frames of some sequences, by row."""

    voxel_size = DEFAULT_VOXEL

    def __init__(self, sequences, clouds: dict):
        """`clouds`: (sequence path, frame) -> cloud, shared by the Frames of one world."""
        self.rows = [(sequence, frame) for sequence in sequences for frame in range(len(sequence))]
        self.poses = np.concatenate([sequence.poses for sequence in sequences])
        self._clouds = clouds

    def cloud(self, row: int) -> np.ndarray:
        sequence, frame = self.rows[row]
        if (sequence.path, frame) not in self._clouds:
            self._clouds[sequence.path, frame] = downsample(sequence.read(frame).points, self.voxel_size)
        return self._clouds[sequence.path, frame]

    def load(self, place: Place) -> np.ndarray:  # what `verify` asks of place scans
        return self.cloud(place.frame)


def pose_ranked_search(search, encoder, query_vectors, db_vectors, query_payloads, db_payloads,
                       query_frames: Frames, db_frames: Frames, verify_top: int = LOCATE_VERIFY_TOP):
    """What `locate` answers: `search`'s LOCATE_K best, the first `verify_top` registered and, where one verifies,
    the LOCATE_K nearest its pose of those and of the `pose_neighbours` best by cosine within `pose_neighbourhood`
    (the rows a database search within that radius returns). Distances: the retrieved ones, ascending."""

    def ranked(row: int, allowed: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        ids, distances = search(row, allowed, max(k, LOCATE_K))
        matches = matches_of(row, ids, distances)
        best = verify(query_frames.cloud(row), matches[:verify_top], db_frames,
                      until_verified=not LOCALISE.register_all).best
        if best is not None:
            pose = best.world_T_query
            metres = np.linalg.norm(db_frames.poses[allowed, :2, 3] - pose[:2, 3], axis=1)
            near = allowed[metres <= LOCALISE.pose_neighbourhood]
            near = near[np.argsort(-(db_vectors[near] @ query_vectors[row]), kind="stable")[:LOCALISE.pose_neighbours]]
            near = near[~np.isin(near, ids)]
            matches = nearest_first(matches + matches_of(row, near, np.zeros(len(near)), registered=False), pose)
        return np.array([m.place.frame for m in matches[:k]]), np.sort(distances)[:min(k, len(matches))]

    def matches_of(row: int, ids: np.ndarray, distances: np.ndarray, registered: bool = True) -> list[Match]:
        """Matches for `verify` (with the encoder's yaws where it has them) or, not `registered`, for ordering."""
        yaws = encoder.rerank(query_payloads[row], db_payloads[ids]).yaws if registered and encoder is not None \
            else [None] * len(ids)
        return [Match(Place("db", int(i), np.empty(0), pose=db_frames.poses[i]), 1.0 - d, float(d), yaw)
                for i, d, yaw in zip(ids, distances, yaws, strict=True)]

    return ranked


def kind_recall(result: dict, labels: np.ndarray) -> dict:
    """Recall@1 of the scored queries of each revisit kind, with their count (None where there is none)."""
    queries = result["queries"]
    scored = queries["has_positive"]
    radius = (PLACES if result["protocol"] == "pnv" else LOOP_CLOSURE).positive_radius
    hit = queries["true_distance"] <= radius
    kinds = labels[queries["query_id"]]
    out = {}
    for name in SHOWN_KINDS:
        chosen = scored & (kinds == KINDS.index(name))
        out[name] = (float(hit[chosen].mean()), int(chosen.sum())) if chosen.any() else (None, 0)
    return out


def distance_band_hits(result: dict, db_poses: np.ndarray, query_poses: np.ndarray) -> np.ndarray:
    """(hits, scored queries) per band of distance from the query to the nearest database frame: (bands, 2)."""
    queries = result["queries"]
    scored = queries["has_positive"]
    dims = PLACES.position_dims
    nearest, _ = cKDTree(db_poses[:, :dims, 3]).query(query_poses[queries["query_id"], :dims, 3])
    band = np.digitize(nearest, DISTANCE_BANDS)
    hit = queries["true_distance"] <= PLACES.positive_radius
    return np.array([((hit & scored & (band == b)).sum(), (scored & (band == b)).sum())
                     for b in range(len(DISTANCE_BANDS) + 1)])


def one_after_the_other(sequences) -> list[np.ndarray]:
    """Each session's times when they are driven one after the other, BREAK seconds apart."""
    times, offset = [], 0.0
    for sequence in sequences:
        times.append(sequence.times - sequence.times[0] + offset)
        offset = times[-1][-1] + BREAK
    return times


def score_world(ranker: Ranker, sequences, clouds: dict) -> dict:
    """`clouds`: the world's downsampled clouds (`Frames`), shared by its rankers."""
    encoded = [ranker.encode(s) for s in sequences]
    times = one_after_the_other(sequences)
    vectors = np.concatenate([v for v, _ in encoded])
    every = Frames(sequences, clouds)
    frames = {s.name: Frames([s], clouds) for s in sequences}
    joined = (vectors, np.concatenate([p for _, p in encoded]) if ranker.reranks else None)
    loop = evaluate_within_sequence(vectors, np.concatenate([s.poses for s in sequences]), np.concatenate(times),
                                    LOOP_CLOSURE, ranker.search(joined, joined, every, every))
    loop_labels = np.concatenate(classify_revisits([s.poses for s in sequences], times))

    by_name = {s.name: e for s, e in zip(sequences, encoded, strict=True)}
    sessions = [Session(s.name, v, s.poses) for s, (v, _) in zip(sequences, encoded, strict=True)]
    places = evaluate_session_pairs(sessions, PLACES, search_for=(
        lambda db, query: ranker.search(by_name[query.name], by_name[db.name], frames[query.name], frames[db.name]))
        if ranker.reranks or ranker.by_pose else None)
    pooled = {name: [0.0, 0] for name in SHOWN_KINDS}
    bands = np.zeros((len(DISTANCE_BANDS) + 1, 2), dtype=np.int64)
    sequence_of = {s.name: s for s in sequences}
    for pair in places["pairs"]:
        db, query = sequence_of[pair["database"]], sequence_of[pair["query"]]
        labels = classify_revisits([db.poses, query.poses], one_after_the_other([db, query]))[1]
        for name, (recall, count) in kind_recall(pair, labels).items():
            if count:
                pooled[name][0] += recall * count
                pooled[name][1] += count
        bands += distance_band_hits(pair, db.poses, query.poses)
    return {"kitti_revisits": loop["num_with_positive"], "kitti_recall_at_1": loop["recall_at_1"],
            "kitti_max_f1": loop["max_f1"], "kitti_kinds": kind_recall(loop, loop_labels),
            "pnv_recall_at_1": places["recall_at_1"], "pnv_recall_at_1_percent": places["recall_at_1_percent"],
            "pnv_kinds": {name: (total / count if count else None, count) for name, (total, count) in pooled.items()},
            "pnv_bands": [(hits / count if count else None, count) for hits, count in bands.tolist()]}


def percent(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def counted_cell(recalls) -> str:
    return " / ".join(f"{percent(recall)} ({count})" for recall, count in recalls)


HEADER = ["| world | encoder | kitti-logg3d revisits | recall@1 % | max-F1 | recall@1 % same / opposite / lateral "
          "(queries) | pnv recall@1 % | pnv recall@1% % | pnv recall@1 % same / opposite / lateral (queries) "
          "| pnv recall@1 % at 0-4 / 4-10 / 10-25 m from the nearest database frame (queries) |",
          "|---|---|---|---|---|---|---|---|---|---|"]


def row(world: str, spec: str, r: dict) -> str:
    max_f1 = "-" if r["kitti_max_f1"] is None else f"{r['kitti_max_f1']:.3f}"
    return (f"| {world} | {spec} | {r['kitti_revisits']} | {percent(r['kitti_recall_at_1'])} | {max_f1} | "
            f"{counted_cell(r['kitti_kinds'].values())} | {percent(r['pnv_recall_at_1'])} | "
            f"{percent(r['pnv_recall_at_1_percent'])} | {counted_cell(r['pnv_kinds'].values())} | "
            f"{counted_cell(r['pnv_bands'])} |")


def sessions_of(world: Path) -> list:
    return [open_sequence(path) for path in sorted(world.iterdir()) if (path / "poses.txt").is_file()]


def simulated_worlds(work: Path, seed: int, frames: int, sensor: str, run: int) -> dict[str, Path]:
    folders = {}
    for world in WORLDS:
        folder = work / f"{world}-{sensor}-seed{seed}-{frames}f-run{run}"
        if not (folder / "world.json").is_file():
            simulate(world, seed, 2, frames, sensor, folder, progress=False)
        folders[world] = folder
    return folders


def score_worlds(rankers: list[Ranker], worlds: dict[str, Path]) -> dict:
    results = {}
    for name, folder in worlds.items():
        sequences, clouds = sessions_of(folder), {}
        for ranker in rankers:
            results[f"{name} | {ranker.spec}"] = result = score_world(ranker, sequences, clouds)
            print(row(name, ranker.spec, result), flush=True)
    return results


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", nargs="+", type=Path, help="simulate output folders (default: simulate here)")
    parser.add_argument("--encoders", nargs="+", default=["scancontext", "bspr", "logpr"])
    parser.add_argument("--frames", type=int, default=300, help="frames per simulated session")
    parser.add_argument("--sensor", default="hdl64", help="sensor of the simulated worlds")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated worlds")
    parser.add_argument("--work", type=Path, default=Path("var/benchmarks/accuracy"))
    parser.add_argument("--once", action="store_true", help="skip the second simulation and comparison")
    parser.add_argument("--hku", action="store_true", help="also score the real hku_1 run")
    parser.add_argument("--pose-ranked", action="store_true",
                        help="also each encoder ranking nearest the verified pose first, as a service query does")
    parser.add_argument("--verify-top", type=int, default=LOCATE_VERIFY_TOP,
                        help="with --pose-ranked: places registered a query")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's); 1 when other jobs "
                        "share the cores, where two OpenMP threads each slow everything down")
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    rankers = [Ranker(spec) for spec in args.encoders]
    if args.pose_ranked:
        rankers = [twin for ranker in rankers for twin in (ranker, ranker.pose_ranked(args.verify_top))]

    print("\n".join(HEADER))
    if args.worlds:
        score_worlds(rankers, {folder.name: folder for folder in args.worlds})
    else:
        first = score_worlds(rankers, simulated_worlds(args.work, args.seed, args.frames, args.sensor, 1))
        if not args.once:
            second = score_worlds(rankers, simulated_worlds(args.work, args.seed, args.frames, args.sensor, 2))
            same = json.dumps(first, sort_keys=True) == json.dumps(second, sort_keys=True)
            print(f"second run from a fresh simulation identical: {same}")
    if args.hku:
        hku = open_sequence(HKU)
        for ranker in rankers:
            encoded = ranker.encode(hku)
            frames = Frames([hku], {})
            result = evaluate_within_sequence(encoded[0], hku.poses, hku.times, LOOP_CLOSURE,
                                              ranker.search(encoded, encoded, frames, frames))
            print(f"hku_1 (real Livox Avia), {ranker.spec}: kitti-logg3d recall@1 {percent(result['recall_at_1'])}% "
                  f"of {result['num_with_positive']} revisits, max-F1 {result['max_f1']:.3f}")


if __name__ == "__main__":
    main()
