"""Encoding whole sequences for scoring, and retrieval by an encoder's own exact distance."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from tqdm import tqdm

from lidarplace.evaluation.retrieval import Search, rerank_search
from lidarplace.models.encoder import Encoder
from lidarplace.scans.sequence import Sequence

RAY_BATCH = 32  # frames a Ray task encodes


def encode_sequence(encoder: Encoder, sequence: Sequence, keep_payloads: bool, progress: bool = True,
                    ray: str | None = None, workers: int | None = None,
                    encoded: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Every frame's vector (F, dim) and, for re-ranking, its payloads stacked on axis 0; with `ray` (a cluster
    address, `lidarplace.index.cluster`), encoded by its `workers` in batches of RAY_BATCH frames.
    `progress`: a progress bar; `encoded(frames)`: called with the frames encoded so far."""
    descriptions = []

    def add(described: list) -> None:
        descriptions.extend(described)
        bar.update(len(described))
        if encoded is not None:
            encoded(len(descriptions))

    with tqdm(total=len(sequence), desc=f"encoding {sequence.name}", unit="scan", disable=not progress) as bar:
        if ray is None:
            for index in range(len(sequence)):
                add([encoder.describe(sequence.read(index).points)])
        else:
            from lidarplace.index.cluster import RayEncoding

            batches = [list(range(start, min(start + RAY_BATCH, len(sequence))))
                       for start in range(0, len(sequence), RAY_BATCH)]
            with RayEncoding(encoder, sequence.path, ray, workers) as cluster:
                for described in cluster.describe(batches):
                    add(described)
    vectors = np.stack([d.vector for d in descriptions])
    return vectors, np.stack([d.payload for d in descriptions]) if keep_payloads else None


def encoder_search(encoder: Encoder, query: tuple, database: tuple, candidates: int) -> Search:
    """Cosine candidates re-ranked by the encoder's exact distance; query and database are
    (vectors, payloads) pairs from `encode_sequence`."""
    (query_vectors, query_payloads), (db_vectors, db_payloads) = query, database
    return rerank_search(query_vectors, db_vectors, candidates,
                         lambda row, rows: encoder.rerank(query_payloads[row], db_payloads[rows]).distances)
