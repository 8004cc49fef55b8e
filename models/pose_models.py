"""A map's pose model on disk, of either kind, loaded for inference: an APR (`apr.json`, `lidarplace.models.apr`)
or a scene-coordinate model (`scr.json`, `lidarplace.models.scene_coordinates`), each beside its
`model.safetensors` (written by `lidarplace.training`); and the copy a database carries in `<database>/pose_model/`."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from lidarplace.files import write_atomic
from lidarplace.models import apr, scene_coordinates
from lidarplace.models.apr import PoseRegressor
from lidarplace.models.pose_common import PoseModelError
from lidarplace.models.scene_coordinates import SceneCoordinateRegressor

DATABASE_FOLDER = "pose_model"
WEIGHTS = "model.safetensors"
METAS = (apr.META, scene_coordinates.META)

PoseModel = PoseRegressor | SceneCoordinateRegressor


def load_pose_model(folder: str | os.PathLike) -> PoseModel:
    folder = Path(folder)
    if not (folder / WEIGHTS).is_file() or not any((folder / meta).is_file() for meta in METAS):
        raise PoseModelError(f"{folder}: not a pose-model checkpoint; expected {WEIGHTS} and "
                             f"{' or '.join(METAS)} (from `lidarplace train-pose`)")
    if (folder / scene_coordinates.META).is_file():
        return scene_coordinates.load_scene_coordinates(folder)
    return apr.load_apr(folder)


def attach_to_database(checkpoint: str | os.PathLike, database_path: str | os.PathLike) -> Path:
    """Copy a checkpoint into the database folder, replacing the one there (of either kind) by renaming a
    complete copy into place: a reader finds the old model, for an instant none, or the new one, never a mix."""
    load_pose_model(checkpoint)  # refuse a broken checkpoint before touching the database
    source, target = Path(checkpoint), Path(database_path) / DATABASE_FOLDER
    staging, old = target.with_name(f".{DATABASE_FOLDER}.new"), target.with_name(f".{DATABASE_FOLDER}.old")
    for leftover in (staging, old):  # of an attachment that a crash interrupted
        shutil.rmtree(leftover, ignore_errors=True)
    staging.mkdir(parents=True)
    meta = next(name for name in (scene_coordinates.META, apr.META) if (source / name).is_file())
    for name in (WEIGHTS, meta):
        write_atomic(staging / name, (source / name).read_bytes())
    if target.exists():
        target.rename(old)
    staging.rename(target)
    shutil.rmtree(old, ignore_errors=True)
    return target


def database_pose_model(database_path: str | os.PathLike) -> PoseModel | None:
    folder = Path(database_path) / DATABASE_FOLDER
    return load_pose_model(folder) if folder.is_dir() else None
