"""The SQLite side of a place database: the source of truth for places, their descriptors and payloads.

Every write transaction raises the `generation` counter by one and stamps the rows it writes with it;
deleted ids go to `removed` with the generation of their deletion. An in-memory FAISS index that knows
generation g catches up by re-reading the rows and removals stamped after g.
"""

from __future__ import annotations

import functools
import io
import math
import sqlite3
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lidarplace.index.errors import PlaceError
from lidarplace.scans.io import NPY_LOCK, load_npy

SCHEMA_VERSION = 1

SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS places (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    session TEXT NOT NULL,
    frame INTEGER NOT NULL,
    timestamp REAL,
    x REAL,
    y REAL,
    pose BLOB,
    source TEXT,
    descriptor BLOB NOT NULL,
    payload BLOB,
    generation INTEGER NOT NULL,
    UNIQUE (session, frame)
);
CREATE INDEX IF NOT EXISTS places_generation ON places (generation);
CREATE INDEX IF NOT EXISTS places_timestamp ON places (timestamp);
CREATE INDEX IF NOT EXISTS places_position ON places (x, y);
CREATE TABLE IF NOT EXISTS removed (id INTEGER PRIMARY KEY, generation INTEGER NOT NULL);
CREATE INDEX IF NOT EXISTS removed_generation ON removed (generation);
"""

COLUMNS = "id, session, frame, timestamp, pose, source, descriptor, payload"


@dataclass(frozen=True)
class Place:
    """One stored place. `id` is assigned by the database when None; `pose` is world_T_sensor 4x4."""

    session: str
    frame: int
    vector: np.ndarray
    payload: np.ndarray | None = None
    timestamp: float | None = None
    pose: np.ndarray | None = None
    source: str | None = None
    id: int | None = None


@dataclass(frozen=True)
class PlaceFilter:
    """Metadata restrictions of a search. `time_range` is inclusive, either end may be None; `near` is a
    prior (x, y) in the world frame of the poses and `radius` (metres, 2-D) is required with it. Places without
    a timestamp (pose) never pass a time (position) filter."""

    sessions: Sequence[str] | None = None
    time_range: tuple[float | None, float | None] | None = None
    near: tuple[float, float] | None = None
    radius: float | None = None

    def __post_init__(self):
        if isinstance(self.sessions, str):
            raise PlaceError(f"sessions must be a list of session names, got the string {self.sessions!r}")
        if (self.near is None) != (self.radius is None):
            raise PlaceError("a position filter needs both near=(x, y) and radius (metres)")
        if self.radius is not None and not self.radius > 0:
            raise PlaceError(f"radius must be positive metres, got {self.radius}")
        if self.near is not None and len(self.near) != 2:
            raise PlaceError(f"near must be an (x, y) pair, got {self.near!r}")
        if self.time_range is not None:
            start, end = self.time_range
            if start is not None and end is not None and start > end:
                raise PlaceError(f"time_range starts after it ends: {self.time_range}")

    def sql(self) -> tuple[str, list]:
        clauses, params = [], []
        if self.sessions is not None:
            clauses.append(f"session IN ({', '.join('?' * len(self.sessions))})")
            params.extend(self.sessions)
        if self.time_range is not None:
            start, end = self.time_range
            if start is not None:
                clauses.append("timestamp >= ?")
                params.append(float(start))
            if end is not None:
                clauses.append("timestamp <= ?")
                params.append(float(end))
        if self.near is not None:
            x, y, r = float(self.near[0]), float(self.near[1]), float(self.radius)
            # the bounding box lets SQLite use the (x, y) index; the circle is exact
            clauses.append("x BETWEEN ? AND ? AND y BETWEEN ? AND ? AND (x - ?) * (x - ?) + (y - ?) * (y - ?) <= ?")
            params.extend([x - r, x + r, y - r, y + r, x, x, y, y, r * r])
        return " AND ".join(clauses) or "1", params


def connect(path: Path) -> sqlite3.Connection:
    connection = sqlite3.connect(path, isolation_level=None, timeout=30.0, check_same_thread=False)
    connection.execute("PRAGMA journal_mode = WAL")
    connection.execute("PRAGMA synchronous = FULL")  # an acknowledged commit survives power loss too
    connection.execute("PRAGMA busy_timeout = 30000")
    return connection


def initialise(connection: sqlite3.Connection) -> None:
    connection.executescript(
        f"BEGIN IMMEDIATE; {SCHEMA}"
        "INSERT OR IGNORE INTO meta VALUES ('generation', '0');"
        f"INSERT OR IGNORE INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}'); COMMIT;"
    )


def generation(connection: sqlite3.Connection) -> int:
    return int(connection.execute("SELECT value FROM meta WHERE key = 'generation'").fetchone()[0])


def bump_generation(connection: sqlite3.Connection) -> int:
    """Inside a write transaction: the next generation, stored."""
    new = generation(connection) + 1
    connection.execute("UPDATE meta SET value = ? WHERE key = 'generation'", (str(new),))
    return new


def encode_array(array: np.ndarray | None) -> bytes | None:
    if array is None:
        return None
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(array), allow_pickle=False)
    return buffer.getvalue()


NPY_MAGIC = b"\x93NUMPY"


@functools.lru_cache(maxsize=64)
def _npy_layout(head: bytes) -> tuple[np.dtype, tuple[int, ...], str]:
    """dtype, shape and order of the arrays whose .npy files start with `head` (magic, version 1 or 2, header)."""
    stream = io.BytesIO(head)
    with NPY_LOCK:
        read_header = np.lib.format.read_array_header_1_0 if np.lib.format.read_magic(stream) == (1, 0) \
            else np.lib.format.read_array_header_2_0
        shape, fortran_order, dtype = read_header(stream)
    return dtype, shape, "F" if fortran_order else "C"


def decode_array(blob: bytes | None) -> np.ndarray | None:
    """The array `encode_array` stored. The .npy header is parsed once per distinct header (all of a database's
    payloads share one): np.load, whose header parser is ast.literal_eval, took 82 us a payload, this 6 us."""
    if blob is None:
        return None
    if blob[:6] != NPY_MAGIC or blob[6] not in (1, 2):
        return load_npy(io.BytesIO(blob))  # not what encode_array writes: numpy says what is wrong with it
    length_bytes = 2 if blob[6] == 1 else 4
    start = 8 + length_bytes + int.from_bytes(blob[8:8 + length_bytes], "little")
    dtype, shape, order = _npy_layout(bytes(blob[:start]))
    return np.frombuffer(blob, dtype, count=math.prod(shape), offset=start).reshape(shape, order=order).copy(order="K")


def check_pose(pose: np.ndarray | None, what: str) -> np.ndarray | None:
    if pose is None:
        return None
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise PlaceError(f"{what}: expected a finite 4x4 world_T_sensor pose, got shape {pose.shape}")
    return pose


def row_values(place: Place, dim: int, stamp: int) -> tuple:
    what = f"place ({place.session!r}, frame {place.frame})"
    vector = np.asarray(place.vector, dtype=np.float32)
    if vector.shape != (dim,) or not np.isfinite(vector).all():
        raise PlaceError(f"{what}: expected a finite float32 vector of shape ({dim},), got shape {vector.shape}")
    if abs(float(np.linalg.norm(vector)) - 1.0) > 1e-3:
        raise PlaceError(f"{what}: expected an L2-normalised vector, got norm {np.linalg.norm(vector):.4g}")
    pose = check_pose(place.pose, what)
    x, y = (None, None) if pose is None else (float(pose[0, 3]), float(pose[1, 3]))
    timestamp = None if place.timestamp is None else float(place.timestamp)
    return (place.id, str(place.session), int(place.frame), timestamp, x, y,
            None if pose is None else pose.tobytes(), place.source, vector.tobytes(),
            encode_array(place.payload), stamp)


def insert(connection: sqlite3.Connection, places: Iterable[Place], dim: int, stamp: int) -> list[int]:
    ids = []
    for place in places:
        values = row_values(place, dim, stamp)
        try:
            cursor = connection.execute(
                "INSERT INTO places (id, session, frame, timestamp, x, y, pose, source, descriptor, payload, "
                "generation) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                values,
            )
        except sqlite3.IntegrityError:
            raise PlaceError(
                f"place ({place.session!r}, frame {place.frame}) or id {place.id} is stored already; "
                "expected a new (session, frame) and a new id (use update to change a place)"
            ) from None
        ids.append(cursor.lastrowid)
    if ids:  # an id that comes back after a deletion is no longer removed
        connection.executemany("DELETE FROM removed WHERE id = ?", [(i,) for i in ids])
    return ids


def to_place(row: tuple) -> Place:
    place_id, session, frame, timestamp, pose, source, descriptor, payload = row
    return Place(
        id=place_id, session=session, frame=frame, timestamp=timestamp,
        pose=None if pose is None else np.frombuffer(pose, dtype=np.float64).reshape(4, 4),
        source=source, vector=np.frombuffer(descriptor, dtype=np.float32), payload=decode_array(payload),
    )


def fetch(connection: sqlite3.Connection, ids: Sequence[int]) -> dict[int, Place]:
    places = {}
    unique = list(dict.fromkeys(int(i) for i in ids))
    for start in range(0, len(unique), 900):  # SQLite's bound-parameter limit
        chunk = unique[start:start + 900]
        rows = connection.execute(
            f"SELECT {COLUMNS} FROM places WHERE id IN ({', '.join('?' * len(chunk))})", chunk
        )
        places.update((row[0], to_place(row)) for row in rows)
    return places


def vectors_since(connection: sqlite3.Connection, since: int, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids changed or removed after `since`, ids and vectors of the rows now present among them)."""
    removed = [row[0] for row in connection.execute("SELECT id FROM removed WHERE generation > ?", (since,))]
    rows = connection.execute("SELECT id, descriptor FROM places WHERE generation > ?", (since,)).fetchall()
    ids = np.fromiter((row[0] for row in rows), dtype=np.int64, count=len(rows))
    vectors = np.frombuffer(b"".join(row[1] for row in rows), dtype=np.float32).reshape(len(rows), dim)
    changed = np.concatenate([ids, np.asarray(removed, dtype=np.int64)])
    return changed, ids, vectors
