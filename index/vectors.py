"""The FAISS side of a place database: inner-product indexes chosen by size, filtered search, snapshots.

- Below `EXACT_LIMIT` vectors: exact search, `IndexIDMap2(IndexFlatIP)`.
- From `EXACT_LIMIT` on: `IndexIVFFlat` (inner product) with nlist = round(sqrt(n)) lists, trained on a
  sample of at most `TRAINING_PER_LIST` vectors a list, and `DEFAULT_NPROBE` lists probed. It keeps the
  place ids itself: wrapping IVF in `IndexIDMap2` breaks `remove_ids` (FAISS 1.16 then returns wrong ids
  after a removal), and HNSW cannot remove at all.
- A smaller index goes back to exact search only below half the limit, so sizes near it do not flip-flop.

A search restricted to a set of allowed ids uses an `IDSelectorBatch`; on IVF, when fewer than the wanted
results come back, the number of probed lists is doubled until they do or every list is probed.
"""

from __future__ import annotations

import os
from pathlib import Path

import faiss
import numpy as np

from lidarplace.files import write_atomic

EXACT_LIMIT = 100_000
DEFAULT_NPROBE = 32
TRAINING_PER_LIST = 64
SEED = 1234


def index_kind(count: int, current: str | None = None) -> str:
    if current == "ivf" and count >= EXACT_LIMIT // 2:
        return "ivf"
    return "ivf" if count >= EXACT_LIMIT else "flat"


def kind_of(index: faiss.Index) -> str:
    return "ivf" if isinstance(index, faiss.IndexIVF) else "flat"


def build_index(dim: int, vectors: np.ndarray, ids: np.ndarray, kind: str | None = None) -> faiss.Index:
    """An index of `kind` ("flat" or "ivf"; by size when None) holding `vectors` under `ids`."""
    vectors = np.ascontiguousarray(vectors, dtype=np.float32).reshape(-1, dim)
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    kind = kind or index_kind(len(vectors))
    if kind == "flat":
        index = faiss.IndexIDMap2(faiss.IndexFlatIP(dim))
    else:
        nlist = max(1, min(int(round(np.sqrt(len(vectors)))), len(vectors) // 39))  # FAISS wants 39 a list
        quantizer = faiss.IndexFlatIP(dim)
        index = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        index.cp.seed = SEED
        sample = len(vectors)
        if sample > TRAINING_PER_LIST * nlist:
            sample = TRAINING_PER_LIST * nlist
            vectors_for_training = vectors[np.random.default_rng(SEED).choice(len(vectors), sample, replace=False)]
        else:
            vectors_for_training = vectors
        index.train(vectors_for_training)
        index.nprobe = min(DEFAULT_NPROBE, nlist)
    if len(vectors):
        index.add_with_ids(vectors, ids)
    return index


def search(
    index: faiss.Index, queries: np.ndarray, k: int, allowed: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Top-k inner products and ids (-1 where fewer exist) for each query row, optionally among `allowed`."""
    queries = np.ascontiguousarray(queries, dtype=np.float32)
    available = index.ntotal if allowed is None else min(index.ntotal, len(allowed))
    wanted = min(k, available)
    if wanted == 0:
        return np.zeros((len(queries), 0), np.float32), np.zeros((len(queries), 0), np.int64)
    selector = None if allowed is None else faiss.IDSelectorBatch(np.ascontiguousarray(allowed, dtype=np.int64))
    if not isinstance(index, faiss.IndexIVF):
        params = None if selector is None else faiss.SearchParameters(sel=selector)
        return index.search(queries, wanted, params=params)
    nprobe = index.nprobe
    while True:
        params = faiss.SearchParametersIVF(nprobe=nprobe)
        if selector is not None:
            params.sel = selector
        scores, ids = index.search(queries, wanted, params=params)
        if nprobe >= index.nlist or (ids >= 0).sum(axis=1).min() >= wanted:
            return scores, ids
        nprobe = min(2 * nprobe, index.nlist)


def snapshot_path(folder: Path, generation: int) -> Path:
    return folder / f"vectors-g{generation:012d}.faiss"


def snapshot_generation(path: Path) -> int:
    return int(path.stem.removeprefix("vectors-g"))


def latest_snapshot(folder: Path) -> Path | None:
    snapshots = sorted(folder.glob("vectors-g*.faiss"))
    return snapshots[-1] if snapshots else None


def write_snapshot(folder: Path, index: faiss.Index, generation: int) -> Path:
    """Write the index as generation `generation` (temporary file, fsync, rename), then drop older ones."""
    path = snapshot_path(folder, generation)
    write_atomic(path, faiss.serialize_index(index).tobytes())
    for older in folder.glob("vectors-g*.faiss"):
        if older != path and snapshot_generation(older) < generation:
            older.unlink(missing_ok=True)
    return path


def read_snapshot(path: Path) -> faiss.Index:
    with open(path, "rb") as stream:
        data = np.frombuffer(stream.read(), dtype=np.uint8)
    return faiss.deserialize_index(data)


def remove_leftover_temporaries(folder: Path) -> None:
    """Temporary snapshot files of a writer that died while writing one."""
    for leftover in folder.glob(".vectors-g*.tmp"):
        os.unlink(leftover)
