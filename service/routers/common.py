"""What the routers share: the app's state, the body reader and conversions to response schemas."""

from __future__ import annotations

import numpy as np
from fastapi import Request

from lidarplace.index import Place
from lidarplace.service.answers import pose_list
from lidarplace.service.databases import Databases
from lidarplace.service.errors import Unprocessable
from lidarplace.service.schemas import PlaceInfo
from lidarplace.service.settings import Settings


def settings_of(request: Request) -> Settings:
    return request.app.state.settings


def databases_of(request: Request) -> Databases:
    return request.app.state.databases


def place_info(place: Place) -> PlaceInfo:
    return PlaceInfo(id=place.id, session=place.session, frame=place.frame, timestamp=place.timestamp,
                     pose=pose_list(place.pose), source=place.source)


def parse_pose(values: list[float] | str | None, what: str = "pose") -> np.ndarray | None:
    """A world_T_sensor pose from 12 (3x4, KITTI) or 16 (4x4) row-major values, a list or comma-separated."""
    if values is None:
        return None
    if isinstance(values, str):
        try:
            values = [float(v) for v in values.replace(" ", ",").split(",") if v]
        except ValueError:
            raise Unprocessable(f"{what}: expected 12 or 16 comma-separated numbers, got {values!r}") from None
    array = np.asarray(values, dtype=np.float64)
    if array.size not in (12, 16) or not np.isfinite(array).all():
        raise Unprocessable(f"{what}: expected 12 (3x4) or 16 (4x4) finite row-major values, got {array.size}")
    pose = np.eye(4)
    pose[:3] = array.reshape(-1, 4)[:3]
    if array.size == 16 and not np.allclose(array.reshape(4, 4)[3], [0, 0, 0, 1]):
        raise Unprocessable(f"{what}: the last row of a 4x4 pose must be 0 0 0 1")
    return pose
