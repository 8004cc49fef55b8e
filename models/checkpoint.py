"""Checkpoints of learned encoders: a folder with `model.safetensors` (weights) and `config.json`.

`config.json` holds the encoder's name and its full config (preprocessing and architecture), plus whatever
the trainer records (`training`); the weights' bytes and the config together are the encoder's identity.
The trainer adds `train_state.pt` (optimiser, epoch, history) to resume; encoders never read it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load, save

from lidarplace.files import write_atomic
from lidarplace.models.encoder import EncoderError

WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


@dataclass(frozen=True)
class Checkpoint:
    encoder: str
    config: dict[str, Any]
    weights: bytes  # the safetensors file, as stored
    folder: Path
    training: dict[str, Any] | None = None

    def state_dict(self) -> dict[str, torch.Tensor]:
        return load(self.weights)


def save_checkpoint(folder: str | os.PathLike, encoder: str, config: dict[str, Any],
                    state: dict[str, torch.Tensor], training: dict[str, Any] | None = None) -> Checkpoint:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    weights = save({key: value.detach().cpu().contiguous() for key, value in state.items()})
    document = {"encoder": encoder, "config": config, "training": training}
    write_atomic(folder / WEIGHTS_FILE, weights)
    write_atomic(folder / CONFIG_FILE, (json.dumps(document, indent=2, sort_keys=True) + "\n").encode())
    return Checkpoint(encoder, config, weights, folder, training)


def load_checkpoint(folder: str | os.PathLike, encoder: str | None = None) -> Checkpoint:
    """Read a checkpoint folder; with `encoder`, refuse one written for another encoder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise EncoderError(f"{folder}: no checkpoint folder there (expected {WEIGHTS_FILE} and {CONFIG_FILE})")
    missing = [name for name in (WEIGHTS_FILE, CONFIG_FILE) if not (folder / name).is_file()]
    if missing:
        raise EncoderError(f"{folder}: not a checkpoint, {' and '.join(missing)} missing")
    try:
        document = json.loads((folder / CONFIG_FILE).read_text())
        name, config = document["encoder"], document["config"]
    except (json.JSONDecodeError, KeyError, TypeError) as error:
        raise EncoderError(f"{folder / CONFIG_FILE}: not a checkpoint config ({error})") from None
    if encoder is not None and name != encoder:
        raise EncoderError(f"{folder}: a checkpoint of encoder {name!r}, not {encoder!r}")
    weights = (folder / WEIGHTS_FILE).read_bytes()
    try:
        load(weights)
    except Exception as error:  # safetensors raises its own error types for corrupt files
        raise EncoderError(f"{folder / WEIGHTS_FILE}: unreadable safetensors file ({error})") from None
    return Checkpoint(name, config, weights, folder, document.get("training"))
