"""A place database: a folder with a manifest, a SQLite file of places and a FAISS snapshot.

    manifest.json               format, encoder identity (name, version, config, config_hash, dim, and the
                                checkpoint folder of a learned encoder given one), rerank
    places.sqlite               WAL mode; the source of truth (see `lidarplace.index.store`)
    vectors-g<generation>.faiss FAISS snapshot of generation <generation> (see `lidarplace.index.vectors`)
    writer.lock                 flock held by the one writer

A database created with `milvus_uri` keeps its vectors in a Milvus collection instead of FAISS snapshots (the
manifest's `index`; `lidarplace.index.milvus`); everything else below holds for it too, except that its
searches see the collection as its writer last updated it.

Durability: a write is acknowledged when its SQLite transaction has committed. The FAISS file is only a
snapshot, written by `flush` / `close` / `snapshot`; whoever opens the database loads the newest snapshot
not newer than SQLite and replays the rows written after it (all of them when there is none).

Concurrency: one writer process (file lock), any number of reader processes; inside a process, any number
of threads search while one writes. A search reads SQLite in one transaction and searches an in-memory
index brought to exactly that transaction's generation, so it never sees part of a write.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lidarplace.files import write_atomic
from lidarplace.index import store, vectors
from lidarplace.index.errors import (
    DatabaseError,
    DatabaseExistsError,
    DatabaseNotFoundError,
    EncoderMismatchError,
    PlaceError,
    ReadOnlyError,
)
from lidarplace.index.locks import ReadersWriterLock, WriterLock
from lidarplace.index.store import Place, PlaceFilter
from lidarplace.models.encoder import Description, Encoder, Reranked

FORMAT = "lidarplace-place-database/1"
MANIFEST = "manifest.json"
SQLITE = "places.sqlite"
LOCK = "writer.lock"
RERANK_CANDIDATES = 10  # the reference ScanContext's NUM_CANDIDATES_FROM_TREE


@dataclass(frozen=True)
class Match:
    """One search result. `score` is the FAISS inner product (cosine similarity); `distance` is the exact
    re-ranking distance when there was one, else 1 - score; `yaw` (radians, candidate_R_query = Rz(yaw))
    when the re-ranker estimates it."""

    place: Place
    score: float
    distance: float
    yaw: float | None = None

    @property
    def id(self) -> int:
        return self.place.id


def _identity(encoder: Encoder | dict[str, Any]) -> dict[str, Any]:
    identity = encoder.identity if isinstance(encoder, Encoder) else dict(encoder)
    missing = {"name", "version", "config_hash", "dim"} - identity.keys()
    if missing:
        raise DatabaseError(f"encoder identity lacks {', '.join(sorted(missing))}; expected an Encoder")
    return identity


class PlaceDatabase:
    """Open with `PlaceDatabase.create`, `PlaceDatabase.open` or `PlaceDatabase.restore`; close when done."""

    def __init__(self, path: Path, manifest: dict[str, Any], writable: bool):
        self.path = path
        self.manifest = manifest
        self.writable = writable
        self.dim = int(manifest["encoder"]["dim"])
        self._lock = WriterLock(path / LOCK) if writable else None
        self._local = threading.local()
        self._connections: list[sqlite3.Connection] = []
        self._connections_mutex = threading.Lock()
        self._write_mutex = threading.Lock()
        self._index_lock = ReadersWriterLock()
        self._index = vectors.build_index(self.dim, np.zeros((0, self.dim)), np.zeros(0), kind="flat")
        self._generation = 0
        self._snapshot_generation = -1
        self._closed = False
        self._inode = sqlite_inode(path)
        self._milvus = None
        if self._lock is not None:
            self._lock.acquire()
        try:
            self._check_schema()
            milvus = manifest.get("index", {})
            if milvus.get("kind") == "milvus":
                from lidarplace.index.milvus import MilvusVectors

                self._milvus = MilvusVectors(milvus["uri"], milvus["collection"], self.dim, writable)
            else:
                if writable:
                    vectors.remove_leftover_temporaries(path)
                self._load_snapshot()
            self.refresh()
        except BaseException:
            self._release()
            raise

    @property
    def reranks(self) -> bool:
        return bool(self.manifest.get("rerank", True))

    # ---- opening -------------------------------------------------------------------------------------

    @classmethod
    def create(cls, path: str | Path, encoder: Encoder | dict[str, Any], rerank: bool = True,
               milvus_uri: str | None = None) -> PlaceDatabase:
        """A new, empty database for `encoder`, opened for writing. The folder appears whole or not at all.
        `rerank=False` ranks its queries by the descriptors' cosine alone even where the encoder has an exact
        distance of its own. `milvus_uri`: keep the vectors in a new collection there (`lidarplace.index.milvus`)
        instead of an in-process FAISS index."""
        path = Path(path)
        manifest = {"format": FORMAT, "encoder": _identity(encoder), "rerank": bool(rerank)}
        collection = None
        if milvus_uri is not None:
            from lidarplace.index.milvus import MilvusVectors, collection_name

            if path.exists() and (not path.is_dir() or any(path.iterdir())):  # before a collection is made for it
                raise DatabaseExistsError(f"{path}: exists and is not empty; expected a new or empty folder")
            collection = MilvusVectors.create(milvus_uri, collection_name(path.name), manifest["encoder"]["dim"])
            manifest["index"] = {"kind": "milvus", "uri": milvus_uri, "collection": collection.collection}

        def fill(staging: Path) -> None:
            connection = store.connect(staging / SQLITE)
            store.initialise(connection)
            connection.close()
            write_atomic(staging / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())

        try:
            _publish_folder(path, fill)
        except BaseException:
            if collection is not None:
                collection.drop()
            raise
        finally:
            if collection is not None:
                collection.close()
        return cls(path, manifest, writable=True)

    @classmethod
    def open(
        cls, path: str | Path, encoder: Encoder | dict[str, Any] | None = None, writable: bool = False
    ) -> PlaceDatabase:
        """Open an existing database; with `encoder`, refuse it unless that encoder built it."""
        path = Path(path)
        manifest = read_manifest(path)
        if encoder is not None:
            check_encoder(path, manifest, encoder)
        return cls(path, manifest, writable=writable)

    @classmethod
    def restore(cls, snapshot: str | Path, path: str | Path, writable: bool = False) -> PlaceDatabase:
        """Copy a folder written by `snapshot` to `path` (which must be new or empty) and open it."""
        snapshot, path = Path(snapshot), Path(path)
        read_manifest(snapshot)

        def fill(staging: Path) -> None:
            for name in (MANIFEST, SQLITE, *(p.name for p in snapshot.glob("vectors-g*.faiss"))):
                shutil.copy2(snapshot / name, staging / name)

        _publish_folder(path, fill)
        return cls.open(path, writable=writable)

    def _check_schema(self) -> None:
        row = self._connection().execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        if row is None or int(row[0]) != store.SCHEMA_VERSION:
            raise DatabaseError(
                f"{self.path}: places.sqlite has schema version {row and row[0]}; "
                f"expected {store.SCHEMA_VERSION}"
            )

    def _load_snapshot(self) -> None:
        latest = vectors.latest_snapshot(self.path)
        if latest is None:
            return
        with self._read_transaction() as connection:
            current = store.generation(connection)
        at = vectors.snapshot_generation(latest)
        if at > current:  # a snapshot newer than SQLite cannot be trusted; rebuild instead
            return
        try:
            index = vectors.read_snapshot(latest)
        except (OSError, RuntimeError):  # removed by the writer meanwhile, or unreadable: rebuild
            return
        if index.d != self.dim:
            return
        self._index, self._generation, self._snapshot_generation = index, at, at

    # ---- connections and transactions ------------------------------------------------------------------

    def _connection(self) -> sqlite3.Connection:
        if self._closed:
            raise DatabaseError(f"{self.path}: the database is closed")
        connection = getattr(self._local, "connection", None)
        if connection is None:
            if sqlite_inode(self.path) != self._inode:  # a thread's first read of a database deleted or rebuilt since
                raise DatabaseError(f"{self.path}: deleted or replaced since it was opened; open it again")
            connection = store.connect(self.path / SQLITE)
            self._local.connection = connection
            with self._connections_mutex:
                self._connections.append(connection)
        return connection

    @contextmanager
    def _read_transaction(self) -> Iterator[sqlite3.Connection]:
        connection = self._connection()
        connection.execute("BEGIN")
        try:
            yield connection
        finally:
            connection.execute("COMMIT")

    def _write(self, work: Callable[[sqlite3.Connection, int], Any]) -> Any:
        """Run `work(connection, new_generation)` as one write transaction, then update the index."""
        if not self.writable:
            raise ReadOnlyError(f"{self.path}: opened read-only; open it with writable=True to change it")
        with self._write_mutex:
            connection = self._connection()
            connection.execute("BEGIN IMMEDIATE")
            try:
                result = work(connection, store.bump_generation(connection))
                connection.execute("COMMIT")
            except BaseException:
                connection.execute("ROLLBACK")
                raise
        self.refresh()
        return result

    # ---- the in-memory index ----------------------------------------------------------------------------

    @property
    def generation(self) -> int:
        """The generation the in-memory index holds."""
        return self._generation

    @property
    def index_kind(self) -> str:
        return "milvus" if self._milvus is not None else vectors.kind_of(self._index)

    def refresh(self) -> None:
        """Bring the in-memory index up to date with SQLite (other processes' writes)."""
        with self._read_transaction() as connection:
            self._catch_up(connection, store.generation(connection))

    def _catch_up(self, connection: sqlite3.Connection, target: int) -> None:
        """Apply the changes up to `target`, the generation `connection`'s open transaction sees."""
        if self._generation >= target:
            return
        with self._index_lock.writing():
            if self._generation >= target:
                return
            if self._milvus is not None:  # the writer brings the shared collection up to date; readers read it
                self._milvus.catch_up(connection, target)
                self._generation = target
                return
            changed, ids, new_vectors = store.vectors_since(connection, self._generation, self.dim)
            if len(changed):
                self._index.remove_ids(changed)
            if len(ids):
                self._index.add_with_ids(new_vectors, ids)
            current = vectors.kind_of(self._index)
            wanted = vectors.index_kind(self._index.ntotal, current)
            if wanted != current:
                self._index = self._rebuilt(connection, wanted)
            self._generation = target

    def _rebuilt(self, connection: sqlite3.Connection, kind: str | None = None) -> Any:
        _, ids, all_vectors = store.vectors_since(connection, -1, self.dim)
        return vectors.build_index(self.dim, all_vectors, ids, kind=kind)

    def reindex(self) -> None:
        """Rebuild the in-memory index from SQLite with the kind its size calls for (e.g. to retrain IVF); a
        Milvus collection keeps its own index."""
        if self._milvus is not None:
            return
        with self._read_transaction() as connection, self._index_lock.writing():
            self._index = self._rebuilt(connection)
            self._generation = store.generation(connection)

    # ---- writing ------------------------------------------------------------------------------------------

    def add(self, places: Sequence[Place]) -> list[int]:
        """Store `places` in one transaction (all or none); returns their ids."""
        places = list(places)
        if not places:
            return []
        return self._write(lambda connection, stamp: store.insert(connection, places, self.dim, stamp))

    def update(self, place: Place) -> None:
        """Replace every field of the stored place with id `place.id`."""
        if place.id is None:
            raise PlaceError("update needs a place with an id; expected one returned by add or search")

        def work(connection, stamp):
            values = store.row_values(place, self.dim, stamp)
            try:
                cursor = connection.execute(
                    "UPDATE places SET session = ?, frame = ?, timestamp = ?, x = ?, y = ?, pose = ?, "
                    "source = ?, descriptor = ?, payload = ?, generation = ? WHERE id = ?",
                    (*values[1:], place.id),
                )
            except sqlite3.IntegrityError:
                raise PlaceError(
                    f"another place is stored as ({place.session!r}, frame {place.frame}) already"
                ) from None
            if cursor.rowcount == 0:
                raise PlaceError(f"{self.path}: no place with id {place.id}")

        self._write(work)

    def delete(self, ids: Sequence[int]) -> None:
        """Remove the places `ids` in one transaction; refuses (and removes nothing) if one is unknown."""
        ids = [int(i) for i in dict.fromkeys(ids)]
        if not ids:
            return

        def work(connection, stamp):
            unknown = set(ids) - set(store.fetch(connection, ids))
            if unknown:
                raise PlaceError(f"{self.path}: no places with ids {sorted(unknown)}; nothing was deleted")
            connection.executemany("DELETE FROM places WHERE id = ?", [(i,) for i in ids])
            connection.executemany("INSERT OR REPLACE INTO removed VALUES (?, ?)", [(i, stamp) for i in ids])

        self._write(work)

    def drop_collection(self) -> None:
        """Drop the Milvus collection of a Milvus-backed database (the writer, deleting it)."""
        if not self.writable or self._milvus is None:
            raise ReadOnlyError(f"{self.path}: only the writer of a Milvus-backed database drops its collection")
        self._milvus.drop()

    def flush(self) -> None:
        """Write the FAISS snapshot if SQLite has moved past the last one."""
        if not self.writable:
            raise ReadOnlyError(f"{self.path}: opened read-only; only the writer writes FAISS snapshots")
        self.refresh()
        if self._milvus is not None:
            return
        with self._index_lock.reading():
            if self._snapshot_generation != self._generation:
                vectors.write_snapshot(self.path, self._index, self._generation)
                self._snapshot_generation = self._generation

    def snapshot(self, destination: str | Path) -> Path:
        """A consistent copy of the database in `destination` (new or empty), for `restore`. A copy of a
        Milvus-backed database is an embedded one: its vectors are indexed from SQLite when it is opened."""
        destination = Path(destination)
        if destination.exists() and any(destination.iterdir()):
            raise DatabaseExistsError(f"{destination}: exists and is not empty; expected a new or empty folder")
        destination.mkdir(parents=True, exist_ok=True)
        copy = sqlite3.connect(destination / SQLITE)
        try:
            self._connection().backup(copy)
            copied_generation = store.generation(copy)
        finally:
            copy.close()
        with self._index_lock.reading():
            if self._milvus is None and self._generation <= copied_generation:  # an older index is caught up
                vectors.write_snapshot(destination, self._index, self._generation)  # on open; a newer is not
        manifest = {key: value for key, value in self.manifest.items() if key != "index"}
        write_atomic(destination / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
        return destination

    def close(self) -> None:
        """Write the FAISS snapshot (writer) and let go of connections and the writer lock."""
        if self._closed:
            return
        try:
            if self.writable:
                self.flush()
        finally:
            self._release()

    def _release(self) -> None:
        self._closed = True
        if self._milvus is not None:
            self._milvus.close()
        with self._connections_mutex:
            for connection in self._connections:
                connection.close()
            self._connections.clear()
        if self._lock is not None:
            self._lock.release()

    def __enter__(self) -> PlaceDatabase:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- reading ------------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self._connection().execute("SELECT COUNT(*) FROM places").fetchone()[0])

    def get(self, place_id: int) -> Place:
        found = store.fetch(self._connection(), [place_id])
        if place_id not in found:
            raise PlaceError(f"{self.path}: no place with id {place_id}")
        return found[place_id]

    def positions(self) -> np.ndarray:
        """(M, 2) world x, y of the places that have a pose."""
        rows = self._connection().execute("SELECT x, y FROM places WHERE x IS NOT NULL").fetchall()
        return np.asarray(rows, np.float64).reshape(-1, 2)

    def trajectory(self) -> list[tuple[int, str, int, float | None, float, float]]:
        """(id, session, frame, timestamp, x, y) of every place with a pose, by session and frame."""
        return self._connection().execute("SELECT id, session, frame, timestamp, x, y FROM places WHERE x IS NOT "
                                          "NULL ORDER BY session, frame").fetchall()

    def sessions(self) -> list[str]:
        return [row[0] for row in self._connection().execute("SELECT DISTINCT session FROM places ORDER BY 1")]

    def frames(self, session: str) -> set[int]:
        rows = self._connection().execute("SELECT frame FROM places WHERE session = ?", (session,))
        return {row[0] for row in rows}

    def search(
        self,
        vector: np.ndarray,
        k: int = 10,
        where: PlaceFilter | None = None,
        rerank: Callable[[np.ndarray], Reranked] | None = None,
        candidates: int = RERANK_CANDIDATES,
    ) -> list[Match]:
        """The k places closest to `vector`. With `rerank` (candidate payloads -> exact distances), the top
        max(k, candidates) by inner product are re-ranked by it."""
        hook = None if rerank is None else (lambda _, payloads: rerank(payloads))
        return self.search_batch(np.asarray(vector)[None], k, where, hook, candidates)[0]

    def search_batch(
        self,
        queries: np.ndarray,
        k: int = 10,
        where: PlaceFilter | None = None,
        rerank: Callable[[int, np.ndarray], Reranked] | None = None,
        candidates: int = RERANK_CANDIDATES,
    ) -> list[list[Match]]:
        """`search` for each row of `queries`; `rerank(query_row, candidate_payloads)`."""
        queries = np.asarray(queries, dtype=np.float32)
        if queries.ndim != 2 or queries.shape[1] != self.dim or not np.isfinite(queries).all():
            raise PlaceError(f"expected finite query vectors of shape (Q, {self.dim}), got shape {queries.shape}")
        if int(k) != k or k < 1:
            raise PlaceError(f"k must be a positive integer, got {k}")
        fetch = k if rerank is None else max(k, candidates)
        while True:
            with self._read_transaction() as connection:
                target = store.generation(connection)
                self._catch_up(connection, target)
                if self._milvus is not None:
                    scores, ids, places = self._search_milvus(connection, queries, fetch, where)
                    break
                with self._index_lock.reading():
                    if self._generation != target:  # another thread moved the index past our transaction
                        continue
                    allowed = None
                    if where is not None:
                        clause, params = where.sql()
                        rows = connection.execute(f"SELECT id FROM places WHERE {clause}", params).fetchall()
                        allowed = np.fromiter((row[0] for row in rows), dtype=np.int64, count=len(rows))
                    scores, ids = vectors.search(self._index, queries, fetch, allowed)
                places = store.fetch(connection, ids[ids >= 0])
            break
        results = []
        for row, (row_scores, row_ids) in enumerate(zip(scores, ids, strict=True)):
            found = [(float(s), places[int(i)]) for s, i in zip(row_scores, row_ids, strict=True) if i >= 0]
            if rerank is None or not found:
                results.append([Match(place, score, 1.0 - score) for score, place in found[:k]])
                continue
            missing = [place.id for _, place in found if place.payload is None]
            if missing:
                raise DatabaseError(f"{self.path}: places {missing} have no payload to re-rank with")
            reranked = rerank(row, np.stack([place.payload for _, place in found]))
            order = np.argsort(reranked.distances, kind="stable")[:k]
            results.append([
                Match(found[j][1], found[j][0], float(reranked.distances[j]),
                      None if reranked.yaws is None else float(reranked.yaws[j]))
                for j in order
            ])
        return results

    def _search_milvus(self, connection: sqlite3.Connection, queries: np.ndarray, fetch: int,
                       where: PlaceFilter | None) -> tuple[np.ndarray, np.ndarray, dict[int, Place]]:
        """The collection's top `fetch` of each query among the places this transaction sees: a place deleted
        in SQLite but still in the collection (its writer's update not yet there) is left out, and the search
        repeated deeper until `fetch` remain or the collection has no more."""
        limit = fetch
        while True:
            scores, ids = self._milvus.search(queries, limit, where)
            places = store.fetch(connection, ids[ids >= 0])
            kept = (ids >= 0) & np.isin(ids, np.fromiter(places, np.int64, len(places)))
            exhausted = (ids >= 0).sum(axis=1) < limit
            if np.all((kept.sum(axis=1) >= fetch) | exhausted):
                order = np.argsort(~kept, axis=1, kind="stable")[:, :fetch]  # kept first, in rank order
                ids = np.where(np.take_along_axis(kept, order, 1), np.take_along_axis(ids, order, 1), -1)
                return np.take_along_axis(scores, order, 1), ids, places
            limit *= 2

    def search_descriptions(
        self, encoder: Encoder, descriptions: Sequence[Description], k: int = 10, where: PlaceFilter | None = None
    ) -> list[list[Match]]:
        """Search with an encoder's descriptions, re-ranked exactly when the encoder can and the database
        re-ranks (`rerank` of `create`; databases made before it existed do)."""
        check_encoder(self.path, self.manifest, encoder)
        queries = np.stack([description.vector for description in descriptions])
        rerank = None
        if encoder.reranks and self.reranks:
            def rerank(row, payloads):
                return encoder.rerank(descriptions[row].payload, payloads)
        return self.search_batch(queries, k, where, rerank)


def _publish_folder(path: Path, fill: Callable[[Path], None]) -> None:
    """Fill a temporary sibling folder, then rename it to `path` (new or empty), so that it appears whole."""
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise DatabaseExistsError(f"{path}: exists and is not empty; expected a new or empty folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".new"))
    try:
        fill(staging)
        if path.exists():
            path.rmdir()
        staging.rename(path)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def sqlite_inode(path: Path) -> int | None:
    """The inode of the database's SQLite file (another one for a database deleted and built again), or None."""
    try:
        return os.stat(path / SQLITE).st_ino
    except FileNotFoundError:
        return None


def read_manifest(path: Path) -> dict[str, Any]:
    if not path.is_dir():
        raise DatabaseNotFoundError(f"{path}: no place database here (the folder does not exist)")
    manifest_path = path / MANIFEST
    if not manifest_path.is_file() or not (path / SQLITE).is_file():
        raise DatabaseNotFoundError(
            f"{path}: not a place database; expected {MANIFEST} and {SQLITE} in it (create one with "
            "`lidarplace build` or PlaceDatabase.create)"
        )
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as error:
        raise DatabaseError(f"{manifest_path}: not valid JSON ({error})") from None
    if manifest.get("format") != FORMAT:
        raise DatabaseError(f"{manifest_path}: format {manifest.get('format')!r}; expected {FORMAT!r}")
    return manifest


def check_encoder(path: Path, manifest: dict[str, Any], encoder: Encoder | dict[str, Any]) -> None:
    built, given = manifest["encoder"], _identity(encoder)
    for key in ("name", "version", "config_hash"):
        if built[key] != given[key]:
            raise EncoderMismatchError(
                f"{path}: built by encoder {built['name']!r} version {built['version']} (config hash "
                f"{built['config_hash'][:12]}), not by {given['name']!r} version {given['version']} "
                f"(config hash {given['config_hash'][:12]}); use the encoder that built it or build a new database"
            )
