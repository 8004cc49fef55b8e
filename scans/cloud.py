"""The one contract for point clouds (../shared/DESIGN.md, "Conventions"): a float32 array of shape (N, 3)
(x, y, z) or (N, 4) (x, y, z, intensity), finite, and non-empty where that is required.

A cloud is checked once, by `as_cloud`, where it enters: a file or an HTTP body (`scans.io.decode_scan`), an
array given by a caller to a public function (an encoder's `describe`, the functions of `scans.preprocess` and
`scans.projections`). Inside, functions trust it: the preprocessing and projection functions take
`check_input=False` from a caller that has checked the cloud already.

`as_cloud` does not copy an array that is already a float32 cloud, so checking a cloud again costs one pass
over it for finiteness and no memory.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from lidarplace.scans.errors import InputError

NonFinite = Literal["refuse", "drop", "keep"]


class CloudError(InputError):
    """A point cloud that is not a non-empty, finite float array of shape (N, 3) or (N, 4)."""


def as_cloud(points, name: str = "points", *, convert: bool = False, non_finite: NonFinite = "refuse",
             allow_empty: bool = False, return_kept: bool = False):
    """Check that `points` is a cloud and return it as float32 (the same array when it is float32 already).

    - `convert`: accept any numeric array-like (lists, integer arrays) and convert it; without it only a numpy
      float array is a cloud.
    - `non_finite`: what a point with a NaN or infinite value (in any column) does: `"refuse"` it (CloudError),
      `"drop"` it (a new array of the finite points), or `"keep"` it (writers, which store what they are given).
    - `allow_empty`: a cloud without points (also one whose points were all dropped) is accepted.
    - `return_kept`: return `(cloud, kept)`, `kept` the boolean mask of the points kept (None when all were).

    Raises CloudError (an InputError, so a ValueError) naming `name`, the problem and what was expected.
    """
    if non_finite not in ("refuse", "drop", "keep"):
        raise ValueError(f"non_finite must be 'refuse', 'drop' or 'keep', got {non_finite!r}")
    if not isinstance(points, np.ndarray):
        if not convert:
            raise CloudError(name, f"expected a numpy array of shape (N, 3) or (N, 4), got {type(points).__name__}")
        points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise CloudError(name, f"expected shape (N, 3) or (N, 4), got shape {points.shape}")
    if points.dtype.kind not in ("fiu" if convert else "f"):
        expected = "a numeric (float or integer) array" if convert else "a float32 (or other float) array"
        raise CloudError(name, f"expected {expected}, got dtype {points.dtype}")
    if len(points) == 0 and not allow_empty:
        raise CloudError(name, "empty; expected at least one point")
    points = np.asarray(points, dtype=np.float32)
    kept = None
    if non_finite != "keep" and not np.isfinite(points).all():  # the row test below only for a cloud that needs it
        kept = np.isfinite(points).all(axis=1)
        if non_finite == "refuse":
            raise CloudError(name, f"{len(points) - int(kept.sum())} of {len(points)} points have NaN or infinite "
                                   "coordinates; expected finite values")
        if not kept.any() and not allow_empty:
            raise CloudError(name, f"none of its {len(points)} points is finite; expected at least one point with "
                                   "finite x, y, z")
        points = np.compress(kept, points, axis=0)
    return (points, kept) if return_kept else points
