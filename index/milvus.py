"""A place database's vectors in a Milvus collection (pymilvus), for databases that several processes share.

The place records stay in the database folder's SQLite file, the source of truth, with the same durability
rules (docs/database.md); the collection holds, per place, its id, its descriptor and the fields that filters
use (session, timestamp, x, y), and, as the collection property GENERATION_PROPERTY, the SQLite generation it
reflects. The one writer brings the collection up to date after each of its transactions (and on opening it,
which replays what a writer that died between its commit and the collection's update left out); readers in
any process search the collection and read the places it names from SQLite, leaving out places deleted there
since. A search with a filter is one Milvus expression (`expression`), so top-k with a filter returns k where
k pass it.

`uri`: a Milvus server (`http://HOST:19530`) or a local `milvus-lite` file (`*.db`, one machine; the
tests use one). Inner product on L2-normalised descriptors, as the FAISS side. The index (`index_type`): FLAT in
a milvus-lite file, exact, where its AUTOINDEX missed 8-9% of the true top-10 among 100k and 1M bspr
descriptors (docs/scale.md); AUTOINDEX, the server's own choice, on a server.
"""

from __future__ import annotations

import json
import re
import uuid

import numpy as np

from lidarplace.index.errors import DatabaseError
from lidarplace.index.store import PlaceFilter

GENERATION_PROPERTY = "lidarplace.generation"
MAX_SESSION = 256  # characters of a session name (the service's limit)
UPSERT_BATCH = 1000
NOT_LOADED = 101  # Milvus's error code for a search of a collection that is not loaded
# gRPC shares a subchannel, and its reconnection backoff (up to 2 minutes), among the channels of a process to
# one address: after a server restarts, new clients and old would fail for as long; each client gets its own,
# retried at most 2 s apart
GRPC_OPTIONS = {"grpc.use_local_subchannel_pool": 1, "grpc.max_reconnect_backoff_ms": 2000}


class MilvusError(DatabaseError):
    pass


def collection_name(database_name: str) -> str:
    """A new collection's name: the database's name in Milvus's alphabet and a random suffix."""
    stem = re.sub(r"[^A-Za-z0-9_]", "_", database_name)[:100]
    return f"lidarplace_{stem}_{uuid.uuid4().hex[:8]}"


def expression(where: PlaceFilter | None) -> str:
    """The Milvus boolean expression of a filter ("" for none); as `PlaceFilter.sql`, a place without a
    timestamp (pose) never passes a time (position) filter."""
    if where is None:
        return ""
    clauses = []
    if where.sessions is not None:
        clauses.append(f"session in {json.dumps([str(s) for s in where.sessions])}")
    if where.time_range is not None:
        start, end = where.time_range
        if start is not None:
            clauses.append(f"timestamp >= {float(start)!r}")
        if end is not None:
            clauses.append(f"timestamp <= {float(end)!r}")
    if where.near is not None:
        x, y, r = float(where.near[0]), float(where.near[1]), float(where.radius)
        clauses.append(f"x >= {x - r!r} and x <= {x + r!r} and y >= {y - r!r} and y <= {y + r!r} and "
                       f"(x - {x!r}) * (x - {x!r}) + (y - {y!r}) * (y - {y!r}) <= {r * r!r}")
    return " and ".join(f"({clause})" for clause in clauses)


def index_type(uri: str) -> str:
    return "FLAT" if uri.endswith(".db") else "AUTOINDEX"


class MilvusVectors:
    """The collection of one database; `writable` for its one writer."""

    def __init__(self, uri: str, collection: str, dim: int, writable: bool):
        try:
            from pymilvus import MilvusClient
            from pymilvus.exceptions import MilvusException
        except ImportError:
            raise MilvusError("pymilvus is not installed: pip install -e '.[scale]'") from None
        self._errors = (MilvusException, ConnectionError)
        self.uri, self.collection, self.dim, self.writable = uri, collection, dim, writable
        try:
            self._client = MilvusClient(uri, dedicated=True, grpc_options=GRPC_OPTIONS)  # as in `create`
            present = self._client.has_collection(collection)
        except self._errors as error:
            raise MilvusError(f"cannot reach Milvus at {uri!r}: {error}") from None
        if not present:
            raise MilvusError(f"Milvus at {uri!r} has no collection {collection!r} (dropped?); expected the one this "
                              "database was created with")
        self._call(self._client.load_collection, collection)  # a collection not searched since its server started

    @classmethod
    def create(cls, uri: str, collection: str, dim: int) -> MilvusVectors:
        from pymilvus import DataType, MilvusClient
        from pymilvus.exceptions import MilvusException

        client = None
        try:  # a connection of its own (pymilvus shares one among the clients of a URI otherwise)
            client = MilvusClient(uri, dedicated=True, grpc_options=GRPC_OPTIONS)
            schema = client.create_schema(auto_id=False)
            schema.add_field("id", DataType.INT64, is_primary=True)
            schema.add_field("vector", DataType.FLOAT_VECTOR, dim=dim)
            schema.add_field("session", DataType.VARCHAR, max_length=MAX_SESSION)
            for name in ("timestamp", "x", "y"):
                schema.add_field(name, DataType.DOUBLE, nullable=True)
            index = client.prepare_index_params()
            index.add_index("vector", index_type=index_type(uri), metric_type="IP")
            client.create_collection(collection, schema=schema, index_params=index)
            client.alter_collection_properties(collection, properties={GENERATION_PROPERTY: "0"})
        except (MilvusException, ConnectionError) as error:
            raise MilvusError(f"cannot create collection {collection!r} at Milvus {uri!r}: {error}") from None
        finally:
            if client is not None:
                client.close()
        return cls(uri, collection, dim, writable=True)

    def drop(self) -> None:
        self._client.drop_collection(self.collection)

    @property
    def generation(self) -> int:
        """The SQLite generation the collection reflects."""
        properties = self._call(self._client.describe_collection, self.collection).get("properties", {})
        return int(properties.get(GENERATION_PROPERTY, 0))

    def catch_up(self, connection, target: int) -> None:
        """Apply the SQLite changes after the collection's generation, up to `target` (the writer only)."""
        since = self.generation
        if not self.writable or since >= target:
            return
        removed = [row[0] for row in connection.execute("SELECT id FROM removed WHERE generation > ?", (since,))]
        rows = connection.execute("SELECT id, descriptor, session, timestamp, x, y FROM places WHERE generation > ?",
                                  (since,)).fetchall()
        if removed:
            self._call(self._client.delete, self.collection, ids=removed)
        for start in range(0, len(rows), UPSERT_BATCH):
            self._call(self._client.upsert, self.collection, [
                {"id": row[0], "vector": np.frombuffer(row[1], np.float32).tolist(), "session": row[2],
                 "timestamp": row[3], "x": row[4], "y": row[5]} for row in rows[start:start + UPSERT_BATCH]])
        self._call(self._client.alter_collection_properties, self.collection,
                   properties={GENERATION_PROPERTY: str(target)})

    def search(self, queries: np.ndarray, k: int, where: PlaceFilter | None) -> tuple[np.ndarray, np.ndarray]:
        """Top-k inner products and ids (-1 where fewer pass the filter) of each query row."""
        def search():
            return self._client.search(self.collection, data=np.asarray(queries, np.float32).tolist(), limit=k,
                                       filter=expression(where), output_fields=[], search_params={"metric_type": "IP"})

        try:
            hits = search()
        except self._errors as error:
            if getattr(error, "code", None) != NOT_LOADED:
                raise MilvusError(f"Milvus at {self.uri!r}, collection {self.collection!r}: {error}") from None
            # a server restarted since this reader loaded the collection holds it released: load it again
            self._call(self._client.load_collection, self.collection)
            hits = self._call(search)
        scores = np.zeros((len(queries), k), np.float32)
        ids = np.full((len(queries), k), -1, np.int64)
        for row, found in enumerate(hits):
            for column, hit in enumerate(found[:k]):
                scores[row, column], ids[row, column] = hit["distance"], hit["id"]
        return scores, ids

    def _call(self, method, *args, **kwargs):
        try:
            return method(*args, **kwargs)
        except self._errors as error:
            raise MilvusError(f"Milvus at {self.uri!r}, collection {self.collection!r}: {error}") from None

    def close(self) -> None:
        self._client.close()
