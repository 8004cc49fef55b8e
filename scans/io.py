"""Reading and writing single scans.

Every reader returns a `Scan` whose points are float32, in the sensor frame, with non-finite points dropped.
Anything that cannot be read as the format it claims to be raises `ScanReadError`, naming the file and the
problem; a reader never guesses its way to garbage.

Formats (names accepted by ``format=``):

| name  | file                                   | layout                                                        |
|-------|----------------------------------------|---------------------------------------------------------------|
| kitti | KITTI ``.bin``                         | float32 x, y, z, reflectance; 16-byte records                 |
| nclt  | NCLT ``velodyne_sync/*.bin``           | uint16 x, y, z (0.005 m, -100 m), uint8 intensity, laser id; z down |
| pnv   | PointNetVLAD ``.bin``                  | float64 x, y, z; 24-byte records (normalised submaps)         |
| pcd   | ``.pcd``                               | ascii, binary or binary_compressed; every field kept          |
| ply   | ``.ply``                               | ascii or binary vertex element; every property kept           |
| npy   | ``.npy``                               | (N, 3) or (N, 4) numeric array, or a structured array with x, y, z |
| npz   | ``.npz``                               | array ``points`` (or the only array), or arrays x, y, z, intensity |
"""

from __future__ import annotations

import io
import os
import threading
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lidarplace.files import write_atomic
from lidarplace.scans.cloud import CloudError, as_cloud
from lidarplace.scans.errors import InputError
from lidarplace.scans.pcd import PCDFormatError, format_pcd, parse_pcd
from lidarplace.scans.ply import PLYFormatError, parse_ply

FORMATS = ("kitti", "nclt", "pnv", "pcd", "ply", "npy", "npz")
SCAN_SUFFIXES = {".bin": None, ".pcd": "pcd", ".ply": "ply", ".npy": "npy", ".npz": "npz"}
INTENSITY_NAMES = ("intensity", "reflectance", "remission", "i")

# KITTI-like sensors see nothing beyond a few hundred metres; a float32 reading past this is not a coordinate.
_MAX_PLAUSIBLE_COORDINATE = 1e4
_NCLT_RECORD = np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("intensity", "u1"), ("laser_id", "u1")])
_NCLT_SCALE, _NCLT_OFFSET, _NCLT_LASERS = 0.005, -100.0, 32


class ScanReadError(InputError):
    """A scan could not be read: the message names the source and what was wrong."""


@dataclass(frozen=True)
class Scan:
    """One scan: float32 points in the sensor frame, and what the file said about them."""

    points: np.ndarray  # (N, 4) x, y, z, intensity, or (N, 3) when the format has no intensity; float32
    format: str
    fields: tuple[str, ...]  # every field the file held
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # per-point fields besides x, y, z, intensity
    dropped: int = 0  # non-finite points removed while reading

    @property
    def xyz(self) -> np.ndarray:
        """(N, 3) view of the coordinates."""
        return self.points[:, :3]

    @property
    def intensity(self) -> np.ndarray | None:
        return self.points[:, 3] if self.points.shape[1] == 4 else None

    def __len__(self) -> int:
        return len(self.points)

    def bounds(self) -> dict[str, list[float]]:
        low, high = self.xyz.min(axis=0), self.xyz.max(axis=0)
        return {"min": [float(v) for v in low], "max": [float(v) for v in high]}


def guess_format(name: str, data: bytes) -> str:
    """The format of a file from its suffix, or from its first bytes when the suffix says nothing."""
    suffix = Path(name).suffix.lower()
    if suffix in SCAN_SUFFIXES and SCAN_SUFFIXES[suffix]:
        return SCAN_SUFFIXES[suffix]
    if suffix == ".bin":
        return _guess_bin_format(name, data)
    head = data[:16]
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if head.startswith(b"PK\x03\x04"):
        return "npz"
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith((b"# .PCD", b"VERSION", b"FIELDS")):
        return "pcd"
    raise ScanReadError(name, f"unknown scan format (suffix {suffix or 'none'!r}); expected one of "
                              f"{', '.join(FORMATS)} or a file ending in {', '.join(SCAN_SUFFIXES)}")


def _guess_bin_format(name: str, data: bytes) -> str:
    """KITTI, NCLT and PointNetVLAD all use `.bin`: tell them apart by record size and plausible values."""
    size = len(data)
    if size % 16 == 0 and size and _plausible_floats(np.frombuffer(data, "<f4").reshape(-1, 4)[:, :3]):
        return "kitti"
    if size % 8 == 0 and size and int(np.frombuffer(data, _NCLT_RECORD)["laser_id"].max()) < _NCLT_LASERS:
        return "nclt"
    if size % 24 == 0 and size and _plausible_floats(np.frombuffer(data, "<f8").reshape(-1, 3)):
        return "pnv"
    if size == 0:
        raise ScanReadError(name, "file is empty; expected point records")
    raise ScanReadError(
        name, f"{size} bytes do not read as any .bin point format: not whole 16-byte KITTI records of plausible "
              "float32 x, y, z, intensity (truncated?), nor 8-byte NCLT records, nor 24-byte float64 "
              "PointNetVLAD records; pass format= to force one")


def _plausible_floats(xyz: np.ndarray) -> bool:
    largest = np.abs(xyz).max()
    if not np.isfinite(largest):  # slow path only for clouds holding NaN or infinite points
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.any():
            return False
        largest = np.abs(xyz[finite]).max()
    return bool(largest < _MAX_PLAUSIBLE_COORDINATE)


def read_scan(path: str | os.PathLike, format: str | None = None) -> Scan:
    """Read one scan file. `format` forces a format (see `FORMATS`); by default it is guessed."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ScanReadError(path, "no such file") from None
    except IsADirectoryError:
        raise ScanReadError(path, "is a folder, expected a scan file (open it as a sequence)") from None
    return decode_scan(data, format=format, source=str(path))


def decode_scan(data: bytes, format: str | None = None, source: str = "<bytes>") -> Scan:
    """Decode the bytes of a scan file (an HTTP body, for example)."""
    if format is None:
        format = guess_format(source, data)
    format = format.lower()
    decoder = _DECODERS.get(format)
    if decoder is None:
        raise ScanReadError(source, f"unknown scan format {format!r}; expected one of {', '.join(FORMATS)}")
    try:
        points, fields, extra = decoder(data, source)
    except ScanReadError:
        raise
    except (PCDFormatError, PLYFormatError, ValueError, OSError, KeyError, zipfile.BadZipFile) as error:
        raise ScanReadError(source, f"not a valid {format} file: {error}") from None
    return finish_scan(source, format, points, fields, extra)


def finish_scan(source: str, format: str, points: np.ndarray, fields, extra: dict) -> Scan:
    """A Scan of decoded (N, 3) or (N, 4) points: checked (`scans.cloud.as_cloud`), float32, an array of its own
    (not a view of the bytes it was decoded from), non-finite points dropped."""
    try:
        points, kept = as_cloud(points, source, convert=True, non_finite="drop", return_kept=True)
    except CloudError as error:
        raise ScanReadError(source, error.problem) from None
    if kept is not None:  # points is a new array of the finite ones
        extra = {name: values[kept] for name, values in extra.items()}
    elif points.base is not None or not points.flags.c_contiguous:
        points = points.copy(order="C")
    dropped = 0 if kept is None else int(len(kept) - len(points))
    return Scan(points, format, tuple(fields), extra, dropped)


def _records(data: bytes, source: str, dtype: np.dtype, what: str) -> np.ndarray:
    if len(data) == 0:
        raise ScanReadError(source, f"file is empty; expected {what}")
    if len(data) % dtype.itemsize:
        raise ScanReadError(
            source, f"{len(data)} bytes is not a whole number of {dtype.itemsize}-byte {what} "
                    f"({len(data) % dtype.itemsize} bytes left over: truncated or another format)")
    return np.frombuffer(data, dtype=dtype)


def _decode_kitti(data: bytes, source: str):
    records = _records(data, source, np.dtype(("<f4", 4)), "KITTI records (float32 x, y, z, intensity)")
    if not _plausible_floats(records[:, :3]):
        raise ScanReadError(source, "values are not plausible float32 coordinates (|x| >= 1e4 m or none "
                                    "finite): is it an NCLT or PointNetVLAD .bin? pass format=nclt or pnv")
    return records, ("x", "y", "z", "intensity"), {}


def _decode_nclt(data: bytes, source: str):
    records = _records(data, source, _NCLT_RECORD, "NCLT velodyne_sync records (uint16 x, y, z, uint8 i, l)")
    if int(records["laser_id"].max()) >= _NCLT_LASERS:
        raise ScanReadError(source, f"laser ids up to {int(records['laser_id'].max())}, but the HDL-32E has "
                                    f"{_NCLT_LASERS}: not an NCLT velodyne_sync file")
    points = np.column_stack([records[name] for name in ("x", "y", "z", "intensity")]).astype(np.float32)
    points[:, :3] = points[:, :3] * _NCLT_SCALE + _NCLT_OFFSET
    points[:, 1:3] *= -1  # NCLT's frames are z down (x forward, y right); turn them to z up, y left
    extra = {"laser_id": records["laser_id"].astype(np.int16)}
    return points, ("x", "y", "z", "intensity", "laser_id"), extra


def _decode_pnv(data: bytes, source: str):
    records = _records(data, source, np.dtype(("<f8", 3)), "PointNetVLAD records (float64 x, y, z)")
    return records, ("x", "y", "z"), {}


def scan_from_fields(table: np.ndarray, source: str):
    names = table.dtype.names or ()
    if not {"x", "y", "z"} <= set(names):
        raise ScanReadError(source, f"fields {', '.join(names) or 'none'} lack x, y and z")
    intensity_name = next((name for name in INTENSITY_NAMES if name in names), None)
    columns = ("x", "y", "z") if intensity_name is None else ("x", "y", "z", intensity_name)
    points = np.column_stack([table[name].reshape(len(table), -1)[:, 0] for name in columns])
    extra = {name: table[name] for name in names
             if name not in ("x", "y", "z", intensity_name) and not name.startswith("_pad")}
    fields = tuple(name for name in names if not name.startswith("_pad"))
    return points, fields, extra


def _decode_pcd(data: bytes, source: str):
    return scan_from_fields(parse_pcd(data), source)


def _decode_ply(data: bytes, source: str):
    return scan_from_fields(parse_ply(data), source)


def _numeric(array: np.ndarray, source: str, what: str) -> np.ndarray:
    if array.dtype.kind not in "fiu":
        raise ScanReadError(source, f"{what} has dtype {array.dtype}; expected a float or integer array")
    return array


def _from_array(array: np.ndarray, source: str):
    """The points of a plain or structured array; `finish_scan` checks them."""
    if array.dtype.names:
        return scan_from_fields(array, source)
    return array, ("x", "y", "z", "intensity")[: array.shape[-1]] if array.ndim == 2 else (), {}


# numpy parses a .npy header with ast.literal_eval, which CPython 3.11 fails on when two threads run it at once
# ("SystemError: AST constructor recursion depth mismatch", python/cpython#106905; seen as a 500 under 16
# concurrent queries): every load on a thread that may run beside others holds this lock
NPY_LOCK = threading.Lock()


def load_npy(source) -> np.ndarray:
    """`np.load` of one .npy file or buffer, without pickles, one thread at a time."""
    with NPY_LOCK:
        return np.load(source, allow_pickle=False)


def _decode_npy(data: bytes, source: str):
    return _from_array(load_npy(io.BytesIO(data)), source)


def _decode_npz(data: bytes, source: str):
    with NPY_LOCK, np.load(io.BytesIO(data), allow_pickle=False) as archive:
        names = list(archive.files)
        if "points" in names:
            return _from_array(archive["points"], source)
        if {"x", "y", "z"} <= set(names):
            columns = {name: _numeric(archive[name].reshape(-1), source, f"array {name!r}") for name in names}
            if len({len(values) for values in columns.values()}) != 1:
                raise ScanReadError(source, "arrays x, y, z (and intensity) have different lengths")
            intensity = [name for name in INTENSITY_NAMES if name in columns][:1]
            points = np.column_stack([columns[name] for name in ("x", "y", "z", *intensity)])
            return points, tuple(names), {}
        if len(names) == 1:
            return _from_array(archive[names[0]], source)
    raise ScanReadError(source, f"npz holds arrays {', '.join(names) or 'none'}; expected 'points', "
                                "or x, y, z, or a single array")


_DECODERS = {"kitti": _decode_kitti, "nclt": _decode_nclt, "pnv": _decode_pnv, "pcd": _decode_pcd,
             "ply": _decode_ply, "npy": _decode_npy, "npz": _decode_npz}


def write_kitti_bin(path: str | os.PathLike, points: np.ndarray, sync: bool = True) -> None:
    """KITTI `.bin`: float32 x, y, z, intensity records (intensity 0 for an (N, 3) cloud)."""
    cloud = as_cloud(points, convert=True, non_finite="keep", allow_empty=True)
    if cloud.shape[1] == 3:
        cloud = np.column_stack([cloud, np.zeros(len(cloud), np.float32)])
    write_atomic(path, cloud.astype("<f4").tobytes(), sync)


def write_pcd(path: str | os.PathLike, points: np.ndarray, binary: bool = True, sync: bool = True) -> None:
    """PCD v0.7, binary (default) or ascii, with fields x y z [intensity]."""
    write_atomic(path, format_pcd(as_cloud(points, convert=True, non_finite="keep", allow_empty=True), binary=binary),
                 sync)
