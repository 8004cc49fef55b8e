"""Training frames from sequences: each frame's prepared cloud (cached), position, session and world.

A folder given to the trainer is either one sequence, or the output of `lidarplace simulate` (a
`world.json` beside session folders `00`, `01`, ...): the sessions of one world share its coordinates, so
their frames can be positives of each other; frames of different worlds are always negatives.

Prepared clouds are what the encoder's steps 1-3 make of a scan (`LearnedEncoder.prepare`); they are cached
in `cache_dir` per sequence and preprocessing config, so later epochs and later runs do not read scans again.
"""

from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarplace.files import write_atomic
from lidarplace.models.learned import LearnedEncoder
from lidarplace.scans.errors import InputError
from lidarplace.scans.sequence import Sequence, open_sequence


class TrainingDataError(InputError):
    """Training data that cannot give positives and negatives."""


def session_folders(folder: Path) -> list[Path]:
    """The sessions of a `simulate` output folder, or the folder itself when it is one sequence."""
    folder = Path(folder)
    if not folder.is_dir():
        raise TrainingDataError(folder, "not a folder; expected a sequence or a `lidarplace simulate` output")
    if (folder / "world.json").is_file():
        sessions = sorted(path for path in folder.iterdir() if path.is_dir() and (path / "poses.txt").is_file())
        if not sessions:
            raise TrainingDataError(folder, "has world.json but no session folders with poses.txt")
        return sessions
    return [folder]


@dataclass
class FrameSet:
    """Frames of all training (or validation) sequences, in order."""

    clouds: list[np.ndarray]  # prepared (M, 3) float32 clouds
    positions: np.ndarray  # (F, 3) float64, world frame of the frame's world
    poses: np.ndarray  # (F, 4, 4)
    times: np.ndarray  # (F,)
    world: np.ndarray  # (F,) int: frames of different worlds never match
    session: np.ndarray  # (F,) int, unique over all worlds
    session_names: list[str]

    def __len__(self) -> int:
        return len(self.clouds)


def _cached_clouds(sequence: Sequence, encoder: LearnedEncoder, cache_dir: Path | None,
                   progress: bool) -> list[np.ndarray]:
    key = hashlib.sha256(json.dumps([str(sequence.path.resolve()), sequence.frames, encoder.name,
                                     encoder.preprocess], sort_keys=True).encode()).hexdigest()[:16]
    path = None if cache_dir is None else Path(cache_dir) / f"{sequence.name}-{key}.npz"
    if path is not None and path.is_file():
        stored = np.load(path)
        return [stored[f"f{i}"] for i in range(len(sequence))]
    clouds = [encoder.prepare(sequence.read(i).points)
              for i in tqdm(range(len(sequence)), desc=f"prepare {sequence.path.parent.name}/{sequence.name}",
                            unit="frame", disable=not progress, leave=False)]
    if path is not None:
        buffer = io.BytesIO()
        np.savez(buffer, **{f"f{i}": cloud for i, cloud in enumerate(clouds)})
        write_atomic(path, buffer.getvalue())
    return clouds


def load_frames(folders: list[Path], encoder: LearnedEncoder, cache_dir: Path | None = None,
                progress: bool = True) -> FrameSet:
    clouds, poses, times, world, session, names = [], [], [], [], [], []
    for world_id, folder in enumerate(folders):
        for path in session_folders(folder):
            sequence = open_sequence(path)
            if sequence.poses is None:
                raise TrainingDataError(path, "has no poses; training needs one pose per frame")
            clouds += _cached_clouds(sequence, encoder, cache_dir, progress)
            poses.append(sequence.poses)
            times.append(sequence.times if sequence.times is not None else np.arange(len(sequence), dtype=float))
            world += [world_id] * len(sequence)
            session += [len(names)] * len(sequence)
            names.append(f"{Path(folder).name}/{path.name}" if path != Path(folder) else Path(folder).name)
    poses_array = np.concatenate(poses)
    return FrameSet(clouds, poses_array[:, :3, 3].copy(), poses_array, np.concatenate(times), np.array(world),
                    np.array(session), names)
