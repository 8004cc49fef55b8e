"""Scaling out: build throughput on Ray workers, and the Milvus index against FAISS on realistic descriptors.

Builds (`--sequence`, e.g. a simulated session of 300 HDL-64 frames): each encoder (ScanContext, bspr) builds
a fresh database of the sequence in one process (`--threads` torch threads) and on a local Ray cluster with 1
and 2 workers of one torch thread each (`lidarplace build --ray`); wall seconds, the workers' start-up within
them (measured apart: starting the workers and one scan each), and scans a second with and without it.
Beside them, the writer's share: the seconds the one process spends storing the descriptions (SQLite and the
index), measured by storing them again into a new database. From the per-scan costs a model of N machines of C
cores: scans/s = min(N C / encode seconds a scan on one worker, 1 / store seconds a scan), the writer being the
one process that cannot be spread.

Index (`--worlds`, `lidarplace simulate` outputs): bspr descriptors of session 00, perturbed to each of
`--sizes` places as `benchmarks/index_scale.py` makes them, queried with session 01's: the database's FAISS
index for that size (`lidarplace.index.vectors.build_index`) against a Milvus collection in a milvus-lite
file (`--milvus-uri` for a server), both by inner product; seconds to fill, median milliseconds of one top-10
query at a time, recall@10 against exact search.

    .venv/bin/python benchmarks/scale.py --sequence var/apr/urban-9701/00 --worlds var/apr/urban-9701 \\
        var/apr/campus-9702 [--sizes 100000 1000000] [--queries 200] [--threads 2] [--milvus-uri URI]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from index_scale import K, encoded, perturbed

from lidarplace.index import PlaceDatabase
from lidarplace.index import vectors as vector_index
from lidarplace.index.build import build_database
from lidarplace.index.cluster import RayEncoding
from lidarplace.index.milvus import MilvusVectors, collection_name
from lidarplace.index.store import Place
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.sequence import open_sequence

MILVUS_BATCH = 10_000


def build_rows(sequence: Path, work: Path, threads: int) -> list[dict]:
    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level="ERROR", configure_logging=False)
    rows = []
    try:
        for name in ("scancontext", "bspr"):
            encoder = get_encoder(name)
            for workers in (None, 1, 2):
                folder = work / f"{name}-{workers or 'alone'}"
                torch.set_num_threads(threads)
                started = time.perf_counter()
                result = build_database(sequence, folder, encoder, ray=None if workers is None else "auto",
                                        workers=workers)
                seconds = time.perf_counter() - started
                rows.append({"encoder": name, "workers": workers, "scans": result.added, "seconds": seconds,
                             "scans_per_s": result.added / seconds,
                             "startup_seconds": workers and startup_seconds(encoder, sequence, workers) or 0.0})
            rows[-1]["store_seconds_a_scan"] = store_seconds(work / f"{name}-alone", work / f"{name}-stored")
    finally:
        ray.shutdown()
    return rows


def startup_seconds(encoder, sequence: Path, workers: int) -> float:
    """Seconds to start `workers` Ray workers and have each encode its first scan."""
    started = time.perf_counter()
    with RayEncoding(encoder, sequence, "auto", workers) as cluster:
        list(cluster.describe([[0]] * workers))
    return time.perf_counter() - started


def store_seconds(built: Path, fresh: Path) -> float:
    """Seconds a scan the writer spends storing descriptions: those of `built` stored again, in batches of 32."""
    with PlaceDatabase.open(built) as source:
        places = [source.get(row[0]) for row in source.trajectory()]
        encoder = source.manifest["encoder"]
    started = time.perf_counter()
    with PlaceDatabase.create(fresh, encoder) as target:
        for start in range(0, len(places), 32):
            target.add([Place(session=p.session, frame=p.frame, vector=p.vector, payload=p.payload,
                              timestamp=p.timestamp, pose=p.pose, source=p.source) for p in places[start:start + 32]])
    return (time.perf_counter() - started) / len(places)


def print_builds(rows: list[dict], cores: int) -> None:
    print("| encoder | where | scans | wall s | of which workers' start-up s | scans/s | scans/s after start-up |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        where = "one process" if row["workers"] is None else f"Ray, {row['workers']} worker(s)"
        row["steady_scans_per_s"] = row["scans"] / max(row["seconds"] - row["startup_seconds"], 1e-9)
        print(f"| {row['encoder']} | {where} | {row['scans']} | {row['seconds']:.1f} | {row['startup_seconds']:.1f} | "
              f"{row['scans_per_s']:.1f} | {row['steady_scans_per_s']:.1f} |")
    print(f"\nmodel, N machines of {cores} cores: scans/s = min(N x {cores} / encode s a scan, 1 / store s a scan)")
    for name in ("scancontext", "bspr"):
        one = next(r for r in rows if r["encoder"] == name and r["workers"] == 1)
        store = next(r["store_seconds_a_scan"] for r in rows if r["encoder"] == name and "store_seconds_a_scan" in r)
        encode = 1.0 / one["steady_scans_per_s"]
        model = {n: min(n * cores / encode, 1.0 / store) for n in (1, 2, 4, 8, 16, 64)}
        print(f"  {name}: encode {1e3 * encode:.1f} ms a scan a worker (after start-up), store "
              f"{1e3 * store:.2f} ms a scan; " + ", ".join(f"{n}: {rate:.0f}" for n, rate in model.items()))


def index_rows(worlds: list[Path], sizes: list[int], queries: int, uri: str, work: Path) -> list[dict]:
    encoder = get_encoder("bspr")
    cache = work.parent / "cache"
    drives = [encoded(encoder, world / "00", cache) for world in worlds]
    asked = np.concatenate([encoded(encoder, world / "01", cache) for world in worlds])
    asked = asked[np.random.default_rng(0).choice(len(asked), min(queries, len(asked)), replace=False)]
    rows = []
    for size in sizes:
        data = perturbed(np.concatenate(drives), drives, size, np.random.default_rng(size))
        ids = np.arange(len(data), dtype=np.int64)
        exact = vector_index.build_index(data.shape[1], data, ids, kind="flat")
        truth = vector_index.search(exact, asked, K)[1]
        started = time.perf_counter()
        faiss_index = vector_index.build_index(data.shape[1], data, ids)
        rows.append(measured(f"faiss {vector_index.kind_of(faiss_index)}", size, time.perf_counter() - started,
                             lambda q, index=faiss_index: vector_index.search(index, q[None], K)[1][0], asked, truth))
        started = time.perf_counter()
        collection = MilvusVectors.create(uri, collection_name(f"scale_{size}"), data.shape[1])
        try:
            client = collection._client
            for start in range(0, len(data), MILVUS_BATCH):
                client.insert(collection.collection, [
                    {"id": int(i), "vector": data[i].tolist(), "session": "s", "timestamp": None, "x": None,
                     "y": None} for i in range(start, min(start + MILVUS_BATCH, len(data)))])
            client.flush(collection.collection)
            rows.append(measured("milvus", size, time.perf_counter() - started,
                                 lambda q, store=collection: store.search(q[None], K, None)[1][0], asked, truth))
        finally:
            collection.drop()
            collection.close()
    return rows


def measured(name: str, size: int, fill_seconds: float, search, asked: np.ndarray, truth: np.ndarray) -> dict:
    seconds, hits = [], 0
    search(asked[0])  # warm-up
    for query, expected in zip(asked, truth, strict=True):
        started = time.perf_counter()
        found = search(query)
        seconds.append(time.perf_counter() - started)
        hits += len(set(found[found >= 0].tolist()) & set(expected.tolist()))
    return {"index": name, "places": size, "fill_seconds": fill_seconds, "ms": 1e3 * float(np.median(seconds)),
            "recall_at_10": hits / (K * len(asked))}


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", type=Path, help="a session to build (e.g. var/apr/urban-9701/00)")
    parser.add_argument("--worlds", type=Path, nargs="*", default=[], help="`lidarplace simulate` outputs")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the one-process build")
    parser.add_argument("--milvus-uri", default=None, help="a Milvus server (default: a milvus-lite file)")
    parser.add_argument("--work", type=Path, default=Path("var/benchmarks/scale"))
    args = parser.parse_args()
    if args.sequence is None and not args.worlds:
        parser.error("give --sequence (builds), --worlds (index) or both")
    if args.sequence is not None:
        open_sequence(args.sequence)
    args.work.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=args.work))
    try:
        if args.sequence is not None:
            print_builds(build_rows(args.sequence, work, args.threads), cores=os.cpu_count() or 1)
        if args.worlds:
            rows = index_rows(args.worlds, args.sizes, args.queries, args.milvus_uri or str(work / "milvus.db"), work)
            print("\n| index | places | fill s | ms a query (top-10) | recall@10 |")
            print("|---|---|---|---|---|")
            for row in rows:
                print(f"| {row['index']} | {row['places']} | {row['fill_seconds']:.1f} | {row['ms']:.2f} | "
                      f"{row['recall_at_10']:.3f} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
