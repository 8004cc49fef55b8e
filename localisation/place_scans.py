"""Downsampled copies of the places' scans, kept next to a place database for registration.

    <database>/place_scans/manifest.json            {"voxel_size": metres}
    <database>/place_scans/<session>/<frame>.npy    float32 (N, 3), sensor frame, voxel means

Keyed by (session, frame), the key the database itself keeps unique, so the copies survive re-indexing.
Every file is written atomically. A place without a stored copy is read from its `source` file instead, so
keeping copies is optional (off saves space; on makes a database independent of the original recordings).
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lidarplace.files import write_atomic
from lidarplace.index.database import PlaceDatabase
from lidarplace.index.errors import DatabaseError
from lidarplace.index.store import Place
from lidarplace.scans.cloud import as_cloud
from lidarplace.scans.io import load_npy, read_scan
from lidarplace.scans.preprocess import crop_range, voxel_downsample
from lidarplace.scans.sequence import open_sequence

FOLDER = "place_scans"
DEFAULT_VOXEL = 0.25
DEFAULT_MAX_RANGE = 80.0


class MissingPlaceScan(DatabaseError):
    """A place to register has neither a stored copy of its scan nor a readable source file."""


def downsample(points: np.ndarray, voxel_size: float = DEFAULT_VOXEL, max_range: float = DEFAULT_MAX_RANGE
               ) -> np.ndarray:
    """The x, y, z of a cloud within `max_range`, replaced by voxel means: what registration works on."""
    cropped = crop_range(as_cloud(points, "cloud to downsample")[:, :3], 0.0, max_range, check_input=False)
    return voxel_downsample(cropped, voxel_size, check_input=False)


class PlaceScans:
    """The stored copies of one database's place scans."""

    def __init__(self, database_path: str | Path):
        self.folder = Path(database_path) / FOLDER

    @property
    def voxel_size(self) -> float | None:
        manifest = self.folder / "manifest.json"
        return json.loads(manifest.read_text())["voxel_size"] if manifest.is_file() else None

    def _path(self, session: str, frame: int) -> Path:
        if not session or "/" in session or session.startswith("."):
            raise DatabaseError(f"session name {session!r} cannot name a folder; expected no '/' and no leading '.'")
        return self.folder / session / f"{int(frame):06d}.npy"

    def save(self, session: str, frame: int, points: np.ndarray, voxel_size: float = DEFAULT_VOXEL) -> None:
        stored = self.voxel_size
        if stored is not None and stored != voxel_size:
            raise DatabaseError(f"{self.folder}: holds scans at voxel {stored} m, not {voxel_size} m")
        if stored is None:
            write_atomic(self.folder / "manifest.json", json.dumps({"voxel_size": voxel_size}).encode())
        buffer = io.BytesIO()
        np.save(buffer, downsample(points, voxel_size), allow_pickle=False)
        write_atomic(self._path(session, frame), buffer.getvalue())

    def has(self, session: str, frame: int) -> bool:
        return self._path(session, frame).is_file()

    def load(self, place: Place) -> np.ndarray:
        """The stored copy of the place's scan, else its source file, downsampled the same way."""
        path = self._path(place.session, place.frame)
        if path.is_file():
            return load_npy(path)
        if place.source is None or not Path(place.source).is_file():
            raise MissingPlaceScan(
                f"place ({place.session!r}, frame {place.frame}) has no stored scan copy and its source "
                f"{place.source!r} is not a readable file; keep place scans (`lidarplace place-scans`) to register, "
                "or register none (verify_top=0)")
        return downsample(read_scan(place.source).xyz, self.voxel_size or DEFAULT_VOXEL)


def keep_place_scans(database_path: str | Path, sequence_path: str | Path, session: str | None = None,
                     voxel_size: float = DEFAULT_VOXEL, progress: Callable[[int, int], None] | None = None) -> int:
    """Store a downsampled copy of each of the database's places from this sequence; returns how many were
    written (copies stored already are kept)."""
    sequence = open_sequence(sequence_path)
    session = session or sequence.name
    with PlaceDatabase.open(database_path) as database:
        frames = sorted(database.frames(session))
    if not frames:
        raise DatabaseError(f"{database_path}: holds no places of session {session!r}; expected one built from "
                            f"{sequence_path}")
    scans = PlaceScans(database_path)
    todo = [frame for frame in frames if not scans.has(session, frame)]
    for done, frame in enumerate(todo, 1):
        scans.save(session, frame, sequence.read(frame).xyz, voxel_size)
        if progress is not None:
            progress(done, len(todo))
    return len(todo)
