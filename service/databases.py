"""The place databases under DATA/databases: read handles shared by queries, writers opened per write,
encoders rebuilt from each manifest (so a new registered encoder needs no change here)."""

from __future__ import annotations

import re
import shutil
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from lidarplace.index import PlaceDatabase
from lidarplace.index.database import SQLITE, read_manifest, sqlite_inode
from lidarplace.localisation.locate import Localiser
from lidarplace.localisation.place_scans import FOLDER as PLACE_SCANS_FOLDER
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.localisation.verify import CALIBRATION_FILE
from lidarplace.models.encoder import Encoder
from lidarplace.models.pose_common import PoseModelError
from lidarplace.service.batching import EncodeBatcher
from lidarplace.service.encoders import database_encoder, new_encoder, remember
from lidarplace.service.errors import Conflict, NotFound, Unprocessable
from lidarplace.service.schemas import NAME_PATTERN
from lidarplace.service.settings import Settings

# where `lidarplace train-pose --db` puts a model (models.pose_models.DATABASE_FOLDER; named here so that
# a query of a database without one never loads torch)
POSE_MODEL_FOLDER = "pose_model"


@dataclass
class _Handle:
    inode: int  # of the SQLite file it was opened on: a rebuilt database has another
    database: PlaceDatabase
    users: int = 0
    retired: bool = False


def _stamp(path: Path) -> tuple[int, int] | None:
    try:
        status = path.stat()
    except FileNotFoundError:
        return None
    return status.st_ino, status.st_mtime_ns


def _load_pose_model(folder: Path):
    from lidarplace.models.pose_models import load_pose_model  # torch, only where a model is

    return load_pose_model(folder)


class Databases:
    def __init__(self, settings: Settings, jobs_encoding: Callable[[], bool] = lambda: False):
        """`jobs_encoding`: whether a job process encodes on this machine meanwhile (the job manager's)."""
        self.root, self.settings, self.jobs_encoding = settings.databases_dir, settings, jobs_encoding
        self._mutex = threading.Lock()
        self._readers: dict[str, _Handle] = {}
        self._batchers: dict[str, EncodeBatcher] = {}
        self._pose_models: dict[str, tuple] = {}  # name -> (folder stamp, the database's pose model or None)
        self._localisers: dict[str, tuple] = {}  # name -> (what it was built from, the Localiser)
        self._write_locks: dict[str, threading.Lock] = {}

    def path(self, name: str) -> Path:
        if not re.match(NAME_PATTERN, name):
            raise NotFound(f"no database {name!r}: names are 1 to 64 letters, digits, '_', '.' or '-'")
        return self.root / name

    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if re.match(NAME_PATTERN, p.name) and (p / SQLITE).is_file())

    def exists(self, name: str) -> bool:
        return (self.path(name) / SQLITE).is_file()

    @contextmanager
    def reading(self, name: str) -> Iterator[PlaceDatabase]:
        """The shared read-only handle, held open for the block even if the database is deleted or rebuilt
        meanwhile (a replaced handle closes when its last reader leaves). Whatever fails in the block because
        the database went away becomes a 404 (deleted) or a 409 (replaced)."""
        handle = self._lease(name)
        try:
            yield handle.database
        except Exception as error:
            gone = self._gone(name, handle)
            if gone is None:
                raise
            raise gone from error
        finally:
            self._release(handle)

    def _lease(self, name: str) -> _Handle:
        with self._mutex:
            inode = sqlite_inode(self.path(name))
            if inode is None:
                raise NotFound(f"no database {name!r}; create it with POST /v1/databases or a build job")
            handle = self._readers.get(name)
            if handle is None or handle.inode != inode:
                if handle is not None:
                    self._retire(handle)
                handle = _Handle(inode, PlaceDatabase.open(self.path(name)))
                self._readers[name] = handle
            handle.users += 1
            return handle

    def _release(self, handle: _Handle) -> None:
        with self._mutex:
            handle.users -= 1
            if handle.retired:
                self._retire(handle)

    def _retire(self, handle: _Handle) -> None:
        """Close `handle` now if no reader holds it, else when the last one leaves (called under the mutex)."""
        handle.retired = True
        if handle.users == 0:
            handle.database.close()

    def _gone(self, name: str, handle: _Handle) -> NotFound | Conflict | None:
        inode = sqlite_inode(self.path(name))
        if inode is None:
            return NotFound(f"database {name!r} was deleted while the request used it")
        if inode != handle.inode:
            return Conflict(f"database {name!r} was replaced while the request used it; send the request again")
        return None

    def encoder(self, database: PlaceDatabase) -> Encoder:
        """The encoder that built `database` (cached by its config hash)."""
        return self.batcher(database).encoder

    def batcher(self, database: PlaceDatabase) -> EncodeBatcher:
        """The one thread that encodes the query scans of every database of `database`'s encoder."""
        config_hash = database.manifest["encoder"]["config_hash"]
        with self._mutex:
            batcher = self._batchers.get(config_hash)
        if batcher is None:
            encoder = database_encoder(database.path, database.manifest)
            with self._mutex:
                batcher = self._batchers.get(config_hash)
                if batcher is None:
                    settings = self.settings
                    batcher = EncodeBatcher(encoder, settings.encode_max_batch, settings.encode_max_queued,
                                            settings.encode_wait_ms / 1e3, self._encode_threads)
                    self._batchers[config_hash] = batcher
        return batcher

    def _encode_threads(self) -> int:
        """torch threads of the next batch: one while a job encodes here, since a team of two beside a busy job
        process waits on every parallel region for the other core (docs/service.md, "Speed")."""
        return 1 if self.jobs_encoding() else self.settings.encode_threads

    def pose_model(self, name: str, database: PlaceDatabase):
        """The map-free pose model the database carries (`train-pose --db`), or None; loaded again
        when its folder changes."""
        folder = database.path / POSE_MODEL_FOLDER
        while True:
            stamp = _stamp(folder)
            with self._mutex:
                cached = self._pose_models.get(name)
                if cached is not None and cached[0] == stamp:
                    return cached[1]
            try:
                model = None if stamp is None else _load_pose_model(folder)
            except PoseModelError:
                if _stamp(folder) != stamp:  # replaced while it was read: read the new one
                    continue
                raise
            with self._mutex:
                self._pose_models[name] = (stamp, model)
            return model

    def localiser(self, name: str, database: PlaceDatabase) -> Localiser:
        """What answers the queries of `database` (a handle of `reading`), built again when the handle, its pose
        model, its calibration or its place scans change."""
        pose_model = self.pose_model(name, database)
        made_of = (database, pose_model, _stamp(database.path / CALIBRATION_FILE),
                   _stamp(database.path / PLACE_SCANS_FOLDER / "manifest.json"))
        with self._mutex:
            cached = self._localisers.get(name)
        if cached is not None and all(a is b or a == b for a, b in zip(cached[0], made_of, strict=True)):
            return cached[1]
        batcher = self.batcher(database)
        localiser = Localiser(database, batcher.encoder, pose_model, describe=batcher.describe)
        with self._mutex:
            self._localisers[name] = (made_of, localiser)
        return localiser

    def create(self, name: str, encoder_name: str, options: dict, settings: Settings, index: str = "faiss",
               place_scans: bool = True) -> None:
        """A new empty database; with `place_scans`, one that keeps a copy of each place added (places.py)."""
        path = self.path(name)
        if path.exists():
            raise Conflict(f"a database {name!r} exists already; delete it first or choose another name")
        if index == "milvus" and settings.milvus_uri is None:
            raise Unprocessable("index 'milvus' needs a Milvus server: this service has none (setting milvus_uri)")
        PlaceDatabase.create(path, new_encoder(encoder_name, options, settings),
                             milvus_uri=settings.milvus_uri if index == "milvus" else None).close()
        remember(path, encoder_name, options, settings)
        if place_scans:
            PlaceScans(path).start()

    @contextmanager
    def writer(self, name: str) -> Iterator[PlaceDatabase]:
        """The database opened for writing; writes of this process wait for each other, and a job that
        holds the writer lock makes this a 409."""
        path = self.path(name)
        read_manifest(path)
        with self._mutex:
            lock = self._write_locks.setdefault(name, threading.Lock())
        with lock, PlaceDatabase.open(path, writable=True) as database:
            yield database

    def delete(self, name: str) -> None:
        path = self.path(name)
        if not path.exists():
            raise NotFound(f"no database {name!r}")
        trash = path.with_name(f".{name}.deleted")
        shutil.rmtree(trash, ignore_errors=True)  # left by a deletion that a crash interrupted
        with self.writer(name) as database:
            if database.index_kind == "milvus":  # refused (503) while Milvus is down: nothing is deleted then
                database.drop_collection()
            path.rename(trash)  # gone for every reader at once
        with self._mutex:
            handle = self._readers.pop(name, None)
            self._localisers.pop(name, None)
            if handle is not None:
                self._retire(handle)
        shutil.rmtree(trash)

    def size_bytes(self, name: str) -> int:
        return sum(p.stat().st_size for p in self.path(name).iterdir() if p.is_file())

    def close(self) -> None:
        with self._mutex:
            for handle in self._readers.values():
                self._retire(handle)
            self._readers, self._localisers = {}, {}
            batchers, self._batchers = list(self._batchers.values()), {}
        for batcher in batchers:
            batcher.close()
