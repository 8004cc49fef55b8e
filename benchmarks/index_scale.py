"""How the place database's FAISS indexes scale on realistic descriptors: bspr descriptors of simulated scans,
perturbed to 10k, 100k and 1M places.

Descriptors: every frame of session 00 of each `--worlds` folder (`lidarplace simulate` outputs) is encoded with
the bundled bspr weights (cached in `--cache`); the queries are the frames of session 01, the same places driven
again. A database of n places is made of those descriptors and, past their number, of perturbed copies: a base
descriptor plus Gaussian noise, scaled so that a copy is as far from its base as a frame from the next frame of
its drive (about a metre away), then L2-normalised; so the database has the clusters and the spread of a real
drive's places, densely revisited.

For each size and index: build seconds, serialised size, median milliseconds of one query at a time (top-10)
and recall@10 against exact search over the same vectors. Indexes:
- `flat`: exact inner product (the database's index below `lidarplace.index.vectors.EXACT_LIMIT`);
- `ivf`: `IndexIVFFlat` as the database builds it above that limit (nlist = sqrt(n)), at several nprobe;
- `ivfpq+refine`: `IndexIVFPQ` (32 bytes a vector) whose top 4k are re-scored exactly (`IndexRefineFlat`);
- `hnsw` (`--hnsw`): `IndexHNSWFlat` (M 32), which cannot remove vectors (a database would rebuild it).

    .venv/bin/python benchmarks/index_scale.py --worlds var/apr/urban-9101 var/apr/campus-9102 \\
        [--sizes 10000 100000 1000000] [--queries 200] [--threads 2] [--hnsw]
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

import faiss
import numpy as np
from tqdm import tqdm

from lidarplace.index import vectors as vector_index
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.sequence import open_sequence

K = 10


def encoded(encoder, session: Path, cache: Path) -> np.ndarray:
    """(frames, dim) descriptors of every frame of a sequence, cached under a key of its path, size and encoder."""
    sequence = open_sequence(session)
    key = hashlib.sha256(f"{session.resolve()}:{len(sequence)}:{encoder.config_hash}".encode()).hexdigest()[:16]
    file = cache / f"{session.parent.name}-{session.name}-{key}.npy"
    if file.is_file():
        return np.load(file)
    vectors = []
    for start in tqdm(range(0, len(sequence), 16), desc=f"encoding {session}", unit="batch"):
        clouds = [sequence.read(i).points for i in range(start, min(start + 16, len(sequence)))]
        vectors.extend(d.vector for d in encoder.describe_batch(clouds))
    cache.mkdir(parents=True, exist_ok=True)
    np.save(file, np.stack(vectors).astype(np.float32))
    return np.load(file)


def perturbed(base: np.ndarray, drives: list[np.ndarray], count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` unit vectors: `base` first, then noisy copies as far from their base as consecutive frames are."""
    step = np.concatenate([1.0 - np.sum(d[1:] * d[:-1], axis=1) for d in drives])  # 1 - cosine, frame to frame
    sigma = float(np.sqrt(2.0 * np.median(step) / base.shape[1]))  # |noise|^2 = 2 (1 - cos) for a unit base
    extra = max(0, count - len(base))
    copies = base[rng.integers(len(base), size=extra)] + rng.normal(0.0, sigma, (extra, base.shape[1]))
    vectors = np.concatenate([base, copies.astype(np.float32)])[:count]
    print(f"perturbation: sigma {sigma:.4f} a dimension (median 1 - cosine of consecutive frames "
          f"{np.median(step):.4f})")
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def ivfpq_refined(data: np.ndarray) -> faiss.Index:
    nlist = int(round(np.sqrt(len(data))))
    index = faiss.IndexIVFPQ(faiss.IndexFlatIP(data.shape[1]), data.shape[1], nlist, 32, 8,
                             faiss.METRIC_INNER_PRODUCT)
    index.cp.seed = vector_index.SEED
    sample = data[np.random.default_rng(vector_index.SEED).choice(len(data), min(len(data), 256 * nlist),
                                                                  replace=False)]
    refined = faiss.IndexRefineFlat(index)
    refined.train(sample)
    refined.add(data)
    refined.k_factor = 4
    return refined


def hnsw(data: np.ndarray) -> faiss.Index:
    index = faiss.IndexHNSWFlat(data.shape[1], 32, faiss.METRIC_INNER_PRODUCT)
    index.add(data)
    return index


def ms_per_query(index: faiss.Index, queries: np.ndarray, params=None) -> tuple[float, np.ndarray]:
    """Median latency of one query at a time, and the top-k ids of all queries."""
    latencies, ids = [], []
    for query in queries:
        start = time.perf_counter()
        _, found = index.search(query[None], K, params=params)
        latencies.append(time.perf_counter() - start)
        ids.append(found[0])
    return 1e3 * float(np.median(latencies)), np.array(ids)


def recall_at_k(found: np.ndarray, exact: np.ndarray) -> float:
    return float(np.mean([len(set(f) & set(e)) / K for f, e in zip(found, exact, strict=True)]))


def size_mb(index: faiss.Index) -> float:
    return faiss.serialize_index(index).nbytes / 2**20


def timed(build) -> tuple[faiss.Index, float]:
    start = time.perf_counter()
    index = build()
    return index, time.perf_counter() - start


def print_row(size: int, name: str, seconds: float, megabytes: float, ms: float, recall: float) -> None:
    print(f"{size:>9} {name:<22} {seconds:>8.2f} {megabytes:>7.0f} {ms:>9.3f} {recall:>9.3f}", flush=True)


def measure_size(data: np.ndarray, queries: np.ndarray, with_hnsw: bool) -> None:
    """Every index of one database size, each built, measured and dropped in turn (1M vectors take 1 GB)."""
    size, ids = len(data), np.arange(len(data))
    flat, seconds = timed(lambda: vector_index.build_index(data.shape[1], data, ids, kind="flat"))
    ms, exact = ms_per_query(flat, queries)
    print_row(size, "flat (exact)", seconds, size_mb(flat), ms, 1.0)
    flat = None
    ivf, seconds = timed(lambda: vector_index.build_index(data.shape[1], data, ids, kind="ivf"))
    megabytes = size_mb(ivf)
    for nprobe in sorted({min(p, ivf.nlist) for p in (vector_index.DEFAULT_NPROBE, 64, 128)}):
        ms, found = ms_per_query(ivf, queries, faiss.SearchParametersIVF(nprobe=nprobe))
        print_row(size, f"ivf{ivf.nlist} nprobe {nprobe}", seconds, megabytes, ms, recall_at_k(found, exact))
    ivf = None
    refined, seconds = timed(lambda: ivfpq_refined(data))
    megabytes = size_mb(refined)
    for nprobe in (vector_index.DEFAULT_NPROBE, 64):
        faiss.extract_index_ivf(refined).nprobe = nprobe
        ms, found = ms_per_query(refined, queries)
        print_row(size, f"ivfpq+refine nprobe {nprobe}", seconds, megabytes, ms, recall_at_k(found, exact))
    refined = None
    if with_hnsw:
        graph, seconds = timed(lambda: hnsw(data))
        megabytes = size_mb(graph)
        for ef in (64, 128):
            ms, found = ms_per_query(graph, queries, faiss.SearchParametersHNSW(efSearch=ef))
            print_row(size, f"hnsw32 ef {ef}", seconds, megabytes, ms, recall_at_k(found, exact))


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worlds", type=Path, nargs="+", required=True)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--hnsw", action="store_true", help="also build HNSW (minutes at 1M on 2 cores)")
    parser.add_argument("--cache", type=Path, default=Path("var/benchmarks/index_scale"))
    args = parser.parse_args()
    faiss.omp_set_num_threads(args.threads)
    encoder = get_encoder("bspr")
    drives = [encoded(encoder, world / "00", args.cache) for world in args.worlds]
    queries = np.concatenate([encoded(encoder, world / "01", args.cache) for world in args.worlds])
    queries = queries[np.random.default_rng(1).choice(len(queries), min(args.queries, len(queries)), replace=False)]
    base = np.concatenate(drives)
    print(f"faiss {faiss.__version__}, {args.threads} threads; {len(base)} encoded places from "
          f"{len(args.worlds)} worlds, {len(queries)} queries of their second sessions; database exact below "
          f"{vector_index.EXACT_LIMIT}, IVF nprobe {vector_index.DEFAULT_NPROBE} above")
    print(f"{'n':>9} {'index':<22} {'build s':>8} {'MB':>7} {'ms/query':>9} {'recall@10':>9}")
    rng = np.random.default_rng(0)
    for size in args.sizes:
        measure_size(np.ascontiguousarray(perturbed(base, drives, size, rng), dtype=np.float32), queries, args.hnsw)


if __name__ == "__main__":
    main()
