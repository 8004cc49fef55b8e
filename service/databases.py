"""The place databases under DATA/databases: read handles shared by queries, writers opened per write,
encoders rebuilt from each manifest (so a new registered encoder needs no change here)."""

from __future__ import annotations

import os
import re
import shutil
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lidarplace.index import PlaceDatabase
from lidarplace.index.database import SQLITE, read_manifest
from lidarplace.models.encoder import Encoder
from lidarplace.service.encoders import database_encoder, new_encoder, remember
from lidarplace.service.errors import Conflict, NotFound
from lidarplace.service.schemas import NAME_PATTERN
from lidarplace.service.settings import Settings

# where `lidarplace train-pose --db` puts a model (training.pose_models.DATABASE_FOLDER; named here so that
# a query of a database without one never loads torch)
POSE_MODEL_FOLDER = "pose_model"


class Databases:
    def __init__(self, root: Path):
        self.root = root
        self._mutex = threading.Lock()
        self._readers: dict[str, tuple[int, PlaceDatabase]] = {}
        self._encoders: dict[str, Encoder] = {}
        self._pose_models: dict[str, tuple] = {}  # name -> (folder mtime, the database's APR model or None)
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

    def reader(self, name: str) -> PlaceDatabase:
        """The shared read-only handle, reopened when the folder was replaced (deleted and built again)."""
        path = self.path(name)
        try:
            inode = os.stat(path / SQLITE).st_ino
        except FileNotFoundError:
            raise NotFound(f"no database {name!r}; create it with POST /v1/databases or a build job") from None
        with self._mutex:
            cached = self._readers.get(name)
            if cached is not None and cached[0] == inode:
                return cached[1]
            database = PlaceDatabase.open(path)
            self._readers[name] = (inode, database)
        if cached is not None:
            cached[1].close()
        return database

    def encoder(self, database: PlaceDatabase) -> Encoder:
        """The encoder that built `database` (cached by its config hash)."""
        config_hash = database.manifest["encoder"]["config_hash"]
        with self._mutex:
            encoder = self._encoders.get(config_hash)
        if encoder is None:
            encoder = database_encoder(database.path, database.manifest)
            with self._mutex:
                self._encoders[config_hash] = encoder
        return encoder

    def pose_model(self, name: str, database: PlaceDatabase):
        """The map-free pose model the database carries (`train-pose --db`), or None; loaded again
        when its folder changes."""
        folder = database.path / POSE_MODEL_FOLDER
        stamp = folder.stat().st_mtime_ns if folder.is_dir() else None
        with self._mutex:
            cached = self._pose_models.get(name)
            if cached is not None and cached[0] == stamp:
                return cached[1]
        model = None
        if stamp is not None:
            from lidarplace.training.pose_models import load_pose_model  # torch, only where a model is

            model = load_pose_model(folder)
        with self._mutex:
            self._pose_models[name] = (stamp, model)
        return model

    def create(self, name: str, encoder_name: str, options: dict, settings: Settings) -> None:
        path = self.path(name)
        if path.exists():
            raise Conflict(f"a database {name!r} exists already; delete it first or choose another name")
        PlaceDatabase.create(path, new_encoder(encoder_name, options, settings)).close()
        remember(path, encoder_name, options, settings)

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
        with self.writer(name):
            path.rename(trash)  # gone for every reader at once
        with self._mutex:
            cached = self._readers.pop(name, None)
        if cached is not None:
            cached[1].close()
        shutil.rmtree(trash)

    def size_bytes(self, name: str) -> int:
        return sum(p.stat().st_size for p in self.path(name).iterdir() if p.is_file())

    def close(self) -> None:
        with self._mutex:
            readers, self._readers = list(self._readers.values()), {}
        for _, database in readers:
            database.close()
