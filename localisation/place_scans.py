"""Downsampled copies of the places' scans, kept next to a place database for registration.

    <database>/place_scans/manifest.json            {"voxel_size": metres, "format": "int16-cm"}
    <database>/place_scans/<session>/<frame>.npz    int16-cm: array `centimetres`, int16 (N, 3), zlib
    <database>/place_scans/<session>/<frame>.npy    float32: float32 (N, 3) metres (a manifest without "format")

Each copy is the scan's voxel means within 80 m, sensor frame. int16 centimetres, compressed, take a third of
float32's bytes and register as float32's did (`benchmarks/place_scan_size.py`, docs/database.md); databases
that kept float32 copies before keep writing and reading float32. Keyed by (session, frame), the key the database
itself keeps unique, so the copies survive re-indexing. Every file is written atomically, and a build writes a
batch's copies before it commits the batch, so a place stored has its copy. A place without a stored copy is
read from its `source` file instead, so keeping copies is optional (the default; off saves the disk).
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from lidarplace.files import write_atomic
from lidarplace.index.build import BuildResult, build_database
from lidarplace.index.database import PlaceDatabase
from lidarplace.index.errors import DatabaseError, PlaceError
from lidarplace.index.store import Place
from lidarplace.models.encoder import Encoder
from lidarplace.scans.cloud import as_cloud
from lidarplace.scans.io import NPY_LOCK, read_scan
from lidarplace.scans.preprocess import crop_range, voxel_downsample
from lidarplace.scans.sequence import open_sequence

FOLDER = "place_scans"
DEFAULT_VOXEL = 0.25
DEFAULT_MAX_RANGE = 80.0  # within int16 centimetres' +-327 m
FORMAT = "int16-cm"  # of new copies
LEGACY_FORMAT = "float32"  # of copies whose manifest names no format
SUFFIXES = {"int16-cm": ".npz", "float32": ".npy"}


class MissingPlaceScan(DatabaseError):
    """A place to register has no readable copy of its scan: a damaged one, or none and no readable source file."""


def downsample(points: np.ndarray, voxel_size: float = DEFAULT_VOXEL, max_range: float = DEFAULT_MAX_RANGE
               ) -> np.ndarray:
    """The x, y, z of a cloud within `max_range`, replaced by voxel means: what registration works on."""
    cropped = crop_range(as_cloud(points, "cloud to downsample")[:, :3], 0.0, max_range, check_input=False)
    return voxel_downsample(cropped, voxel_size, check_input=False)


class PlaceScans:
    """The stored copies of one database's place scans."""

    def __init__(self, database_path: str | Path):
        self.folder = Path(database_path) / FOLDER
        self._manifest: dict | None = None

    @property
    def manifest(self) -> dict | None:
        """{"voxel_size", "format"} of the stored copies, or None where the database keeps none."""
        path = self.folder / "manifest.json"
        if self._manifest is None and path.is_file():
            try:
                manifest = json.loads(path.read_text())
                self._manifest = {"voxel_size": float(manifest["voxel_size"]),
                                  "format": manifest.get("format", LEGACY_FORMAT)}
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
                raise DatabaseError(f"{path}: not a place scans manifest ({error!r}); expected "
                                    '{"voxel_size": metres, "format": "int16-cm"}') from None
            if self._manifest["format"] not in SUFFIXES:
                raise DatabaseError(f"{path}: place scans in format {self._manifest['format']!r}; expected one "
                                    f"of {', '.join(SUFFIXES)} (a newer lidarplace wrote it?)")
        return self._manifest

    @property
    def voxel_size(self) -> float | None:
        return None if self.manifest is None else self.manifest["voxel_size"]

    def start(self, voxel_size: float = DEFAULT_VOXEL) -> None:
        """Keep copies from now on (the manifest), at `voxel_size`; one kept at another voxel is refused."""
        stored = self.voxel_size
        if stored is not None and stored != voxel_size:
            raise DatabaseError(f"{self.folder}: holds scans at voxel {stored} m, not {voxel_size} m")
        if stored is None:
            write_atomic(self.folder / "manifest.json",
                         json.dumps({"voxel_size": voxel_size, "format": FORMAT}).encode())

    def path(self, session: str, frame: int) -> Path:
        """The file of a place's copy; a session that cannot name a folder is refused (PlaceError)."""
        if not session or "/" in session or session.startswith("."):
            raise PlaceError(f"session name {session!r} cannot name a folder; expected no '/' and no leading '.'")
        suffix = SUFFIXES[self.manifest["format"] if self.manifest is not None else FORMAT]
        return self.folder / session / f"{int(frame):06d}{suffix}"

    def save(self, session: str, frame: int, points: np.ndarray, voxel_size: float = DEFAULT_VOXEL) -> None:
        self.start(voxel_size)
        means, buffer = downsample(points, voxel_size), io.BytesIO()
        if self.manifest["format"] == LEGACY_FORMAT:
            np.save(buffer, means, allow_pickle=False)
        else:
            np.savez_compressed(buffer, centimetres=np.round(means * 100.0).astype(np.int16))
        write_atomic(self.path(session, frame), buffer.getvalue())

    def has(self, session: str, frame: int) -> bool:
        return self.path(session, frame).is_file()

    def _read(self, path: Path) -> np.ndarray:
        legacy = self.manifest["format"] == LEGACY_FORMAT
        try:
            with NPY_LOCK:
                loaded = np.load(path, allow_pickle=False)
                if isinstance(loaded, np.lib.npyio.NpzFile):
                    with loaded:
                        loaded = loaded["centimetres"]
            if loaded.dtype != (np.float32 if legacy else np.int16) or loaded.ndim != 2 or loaded.shape[1] != 3:
                raise ValueError(f"holds a {loaded.dtype} array of shape {loaded.shape}")
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error) as error:
            expected = "a float32 (N, 3) .npy" if legacy else "an .npz with an int16 (N, 3) array `centimetres`"
            raise MissingPlaceScan(f"{path}: a damaged place scan copy ({error}); expected {expected}. Delete it "
                                   "and run `lidarplace place-scans` to write it again from the recording") from None
        return loaded if legacy else loaded.astype(np.float32) / np.float32(100.0)

    def load(self, place: Place) -> np.ndarray:
        """The stored copy of the place's scan, else its source file, downsampled the same way."""
        path = self.path(place.session, place.frame)
        if path.is_file():
            return self._read(path)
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


def build_keeping_scans(sequence_path: str | Path, database_path: str | Path, encoder: Encoder,
                        place_scans: bool = True, **options) -> tuple[BuildResult, int]:
    """`build_database` (its `options`), keeping a copy of each place's scan unless `place_scans` is False: a new
    place's as the build reads it, before its batch is committed; then those of places an earlier run stored
    without one (a database continued that kept none). The copies' voxel is the database's own where it keeps
    copies already. Returns the build's result and how many copies were written."""
    if not place_scans:
        return build_database(sequence_path, database_path, encoder, **options), 0
    scans = PlaceScans(database_path)
    voxel_size, written = scans.voxel_size or DEFAULT_VOXEL, 0

    def keep(session: str, frame: int, points: np.ndarray) -> None:
        nonlocal written
        scans.save(session, frame, points, voxel_size)
        written += 1

    result = build_database(sequence_path, database_path, encoder, keep_scan=keep, **options)
    if result.skipped:
        written += keep_place_scans(database_path, sequence_path, result.session, voxel_size)
    return result, written
