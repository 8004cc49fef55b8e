"""Building a place database from a recorded sequence: in batches, one transaction each, resumable.

Places are keyed by (session, frame): a rerun skips the frames stored already, so a build killed half way
continues where it stopped and never stores a frame twice. With `ray`, the batches are encoded by workers of a
Ray cluster (`lidarplace.index.cluster`) and come back in order to this process, the one writer. `keep_scan`
gets each new frame's points before the batch that stores it is committed, so that what it keeps beside the
database (`lidarplace.localisation.place_scans`) is there for every place stored.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarplace.index.database import PlaceDatabase
from lidarplace.index.errors import DatabaseError, RankingMismatchError
from lidarplace.index.store import Place
from lidarplace.models.encoder import Encoder
from lidarplace.scans.sequence import Sequence, open_sequence

KeepScan = Callable[[str, int, np.ndarray], None]  # (session, frame, points)


@dataclass(frozen=True)
class BuildResult:
    session: str
    frames: int  # frames selected by `every`
    added: int
    skipped: int  # stored by an earlier run
    places: int  # places in the database afterwards


def build_database(
    sequence_path: str | Path,
    database_path: str | Path,
    encoder: Encoder,
    every: int = 1,
    batch_size: int = 32,
    session: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    rerank: bool = True,
    ray: str | None = None,
    workers: int | None = None,
    milvus_uri: str | None = None,
    keep_scan: KeepScan | None = None,
) -> BuildResult:
    """Encode every `every`-th frame of the sequence into the database (created when missing, re-ranking its
    queries or not as `rerank` says; a database continued keeps its own choice and refuses the other).
    `progress(n, total)` is called once with the frames stored already, then after each committed batch.
    `ray`: the address of a Ray cluster ("local", "auto", "HOST:PORT") whose `workers` encode the batches.
    `milvus_uri`: a new database keeps its vectors in a Milvus collection there (`lidarplace.index.milvus`).
    `keep_scan(session, frame, points)`: called for each frame added, before its batch is committed."""
    if int(every) != every or every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch size must be a positive integer, got {batch_size}")
    sequence = open_sequence(sequence_path)
    session = session or sequence.name
    database_path = Path(database_path)
    if database_path.exists() and any(database_path.iterdir()):
        database = PlaceDatabase.open(database_path, encoder=encoder, writable=True)
        stored_in = database.manifest.get("index", {}).get("uri")
        if milvus_uri is not None and milvus_uri != stored_in:
            database.close()
            kept = f"in Milvus at {stored_in}" if stored_in else "in its own FAISS index"
            raise DatabaseError(f"{database_path}: keeps its vectors {kept}; continue it without another "
                                "--milvus-uri, or build a new database")
        if database.reranks != rerank:
            database.close()
            raise RankingMismatchError(f"{database_path}: ranks its queries "
                                       f"{'re-ranked' if database.reranks else 'by cosine alone'}; continue it "
                                       f"with rerank {'on (the default)' if database.reranks else 'off (--no-rerank)'}"
                                       ", or build a new database")
    else:
        database = PlaceDatabase.create(database_path, encoder, rerank=rerank, milvus_uri=milvus_uri)
    with database, ExitStack() as stack:
        selected = range(0, len(sequence), every)
        stored = database.frames(session)
        todo = [frame for frame in selected if frame not in stored]
        if progress is not None:
            progress(len(selected) - len(todo), len(selected))
        batches = [todo[start:start + batch_size] for start in range(0, len(todo), batch_size)]
        if ray is None:
            described = (encoder.describe_batch(_read(sequence, session, frames, keep_scan)) for frames in batches)
        else:
            from lidarplace.index.cluster import RayEncoding

            described = stack.enter_context(RayEncoding(encoder, sequence.path, ray, workers)).describe(batches)
        for frames, descriptions in zip(batches, described, strict=True):
            if ray is not None and keep_scan is not None:  # the workers read the scans to encode; read them here too
                _read(sequence, session, frames, keep_scan)
            database.add([
                Place(
                    session=session, frame=frame, vector=description.vector, payload=description.payload,
                    timestamp=None if sequence.times is None else float(sequence.times[frame]),
                    pose=None if sequence.poses is None else sequence.poses[frame],
                    source=str(sequence.frames[frame]),
                )
                for frame, description in zip(frames, descriptions, strict=True)
            ])
            if progress is not None:
                progress(len(frames), len(selected))
        return BuildResult(session=session, frames=len(selected), added=len(todo),
                           skipped=len(selected) - len(todo), places=len(database))


def _read(sequence: Sequence, session: str, frames: list[int], keep_scan: KeepScan | None) -> list[np.ndarray]:
    """The frames' points, each handed to `keep_scan` first where there is one."""
    clouds = [sequence.read(frame).points for frame in frames]
    if keep_scan is not None:
        for frame, points in zip(frames, clouds, strict=True):
            keep_scan(session, frame, points)
    return clouds
