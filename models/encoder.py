"""The encoder interface and the registry of named encoders.

An encoder turns one point cloud into an L2-normalised float32 vector (inner product = cosine similarity),
which the place database searches with FAISS. An encoder whose exact distance is something else
(ScanContext's column-shift distance) also returns a payload per scan, stored with each place, and
implements `rerank` to score FAISS candidates exactly and estimate the yaw between query and candidate.

Identity: `config_hash` is the sha256 of the canonical JSON of (name, version, config), followed by the
checkpoint bytes for learned encoders. A database remembers it and refuses another encoder.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lidarplace.scans.cloud import CloudError, as_cloud


class EncoderError(ValueError):
    """Bad input to an encoder, or an unknown encoder name or option."""


@dataclass(frozen=True)
class Description:
    """What an encoder says about one scan: the FAISS vector and an optional payload for re-ranking."""

    vector: np.ndarray  # float32 (dim,), L2-normalised
    payload: np.ndarray | None = None


@dataclass(frozen=True)
class Reranked:
    """Exact distances of candidates to a query (lower is closer) and, when the encoder knows it, the yaw
    (radians) that rotates the query's points onto each candidate's: candidate_R_query = Rz(yaw)."""

    distances: np.ndarray  # float64 (C,)
    yaws: np.ndarray | None = None  # float64 (C,)


def wrap_angle(radians: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (radians + np.pi) % (2.0 * np.pi) - np.pi


def check_points(points: Any) -> np.ndarray:
    """An encoder's entry check of one point cloud (`scans.cloud.as_cloud`, as EncoderError): the x, y, z of its
    finite points, float32 (N, 3), a view of `points` when they are a float32 cloud without non-finite points
    (a cloud checked where it entered, a file or an HTTP body, is not copied again). Empty when no point is
    finite; each encoder says what it needs."""
    try:
        return as_cloud(points, convert=True, non_finite="drop", allow_empty=True)[:, :3]
    except CloudError as error:
        raise EncoderError(str(error)) from None


def l2_normalise(vectors: np.ndarray) -> np.ndarray:
    vectors = np.asarray(vectors, dtype=np.float32)
    norms = np.linalg.norm(vectors, axis=-1, keepdims=True)
    if np.any(norms == 0):
        raise EncoderError("cannot L2-normalise an all-zero descriptor (the scan has no usable points)")
    return vectors / norms


class Encoder(ABC):
    """A named, versioned, configured descriptor encoder."""

    name: str
    version: str

    def __init__(self, config: dict[str, Any], checkpoint: bytes | None = None):
        self.config = dict(config)
        self.checkpoint = checkpoint
        self._hashed: tuple[str, str] | None = None  # (canonical config, its hash)

    @property
    @abstractmethod
    def dim(self) -> int:
        """Length of the FAISS vector."""

    @property
    def config_hash(self) -> str:
        """SHA-256 of the canonical config and the checkpoint's bytes; kept while the config stays the same, since
        every search checks it and hashing a learned encoder's weights again would cost every query."""
        canonical = json.dumps(
            {"name": self.name, "version": self.version, "config": self.config},
            sort_keys=True,
            separators=(",", ":"),
        )
        if self._hashed is None or self._hashed[0] != canonical:
            digest = hashlib.sha256(canonical.encode())
            if self.checkpoint is not None:
                digest.update(self.checkpoint)
            self._hashed = (canonical, digest.hexdigest())
        return self._hashed[1]

    @property
    def identity(self) -> dict[str, Any]:
        """What a database manifest records about the encoder that built it."""
        return {"name": self.name, "version": self.version, "config": self.config,
                "config_hash": self.config_hash, "dim": self.dim}

    @abstractmethod
    def describe(self, points: np.ndarray) -> Description:
        """Vector (and payload, if the encoder re-ranks) of one point cloud (N, 3) or (N, 4)."""

    def describe_batch(self, clouds: Sequence[np.ndarray]) -> list[Description]:
        return [self.describe(points) for points in clouds]

    def encode(self, points: np.ndarray) -> np.ndarray:
        return self.describe(points).vector

    def encode_batch(self, clouds: Sequence[np.ndarray]) -> np.ndarray:
        if len(clouds) == 0:
            return np.zeros((0, self.dim), dtype=np.float32)
        return np.stack([description.vector for description in self.describe_batch(clouds)])

    @property
    def reranks(self) -> bool:
        """True when the encoder has an exact distance of its own (`rerank`)."""
        return False

    def rerank(self, query_payload: np.ndarray, candidate_payloads: np.ndarray) -> Reranked:
        """Exact distances from the query to each candidate (payloads stacked on axis 0)."""
        raise NotImplementedError(f"encoder {self.name!r} has no exact re-ranking distance")


# Built-in encoders by "module:class", imported only when asked for (the learned ones import torch).
_BUILTIN = {
    "scancontext": "lidarplace.models.scancontext:ScanContext",
    "bspr": "lidarplace.models.bspr:BSPR",
    "logpr": "lidarplace.models.logpr:LoGPR",
}
_REGISTRY: dict[str, Callable[..., Encoder]] = {}
# the encoder of new databases: the best of `benchmarks/accuracy.py` on held-out worlds (README, docs/encoders.md)
DEFAULT_ENCODER = "bspr"


def register_encoder(name: str, factory: Callable[..., Encoder]) -> None:
    if name in _REGISTRY or name in _BUILTIN:
        raise EncoderError(f"an encoder named {name!r} is registered already")
    _REGISTRY[name] = factory


def available_encoders() -> list[str]:
    return sorted({*_BUILTIN, *_REGISTRY})


def get_encoder(name: str, **options: Any) -> Encoder:
    """The encoder registered as `name`, built with `options` (its config fields)."""
    if name in _REGISTRY:
        factory = _REGISTRY[name]
    elif name in _BUILTIN:
        module, attribute = _BUILTIN[name].split(":")
        factory = getattr(importlib.import_module(module), attribute)
    else:
        raise EncoderError(f"unknown encoder {name!r}; expected one of {', '.join(available_encoders())}")
    try:
        return factory(**options)
    except TypeError as error:
        raise EncoderError(f"bad options for encoder {name!r}: {error}") from None


def encoder_from_identity(identity: dict[str, Any], options: dict[str, Any] | None = None) -> Encoder:
    """The encoder a database manifest's `identity` describes, built from `options` when given, else from its
    recorded config, else (a learned encoder) from its bundled weights; EncoderError when none can be built
    or none has the recorded config hash."""
    name, recorded_hash = identity["name"], identity["config_hash"]
    built, problem = None, None
    for attempt in ([options] if options is not None else [identity.get("config", {}), {}]):
        try:
            built = get_encoder(name, **attempt)
        except ValueError as error:
            problem = error
            continue
        if built.config_hash == recorded_hash:
            return built
    if built is None:
        raise EncoderError(f"encoder {name!r} cannot be built again here: {problem}")
    raise EncoderError(f"built by {name!r} with config hash {recorded_hash[:12]}; this installation's has "
                       f"{built.config_hash[:12]} (other weights or version)")
