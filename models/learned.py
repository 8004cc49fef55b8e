"""What the learned encoders (`bspr`, `logpr`) share: preprocessing, weights, batching, the torch forward.

Preprocessing is sensor-agnostic and declared in the config (`preprocess`):

1. keep the points between `min_range` and `max_range` metres of the sensor;
2. draw at most `presample` of them at random (seeded), which bounds the cost of step 3 on dense scans;
3. voxel-downsample at `voxel_size` (so near and far, 16 or 128 beams, give similar densities) and keep at
   most `max_voxels` of the voxel means. This is the *prepared cloud*, what the trainer caches per frame;
4. `network_inputs` (per encoder) turns a prepared cloud into the tensors of its branches, for example a
   point budget of `points` sampled from it and a polar BEV image.

View options (`view_options`, e.g. bspr's `fov_deg`) are preprocessing that fits any checkpoint of the encoder,
so they may be given with trained weights; every other option belongs to the checkpoint.

Weights: `checkpoint=FOLDER` loads a checkpoint (see `lidarplace.models.checkpoint`); without one the bundled
weights under `models/weights/<name>/` are used; when there are none, construction fails unless the caller
asks for `weights="random"` (an untrained model, for tests and for starting a training run).
"""

from __future__ import annotations

import copy
from abc import abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import Field
from torch import nn

from lidarplace.config import Config
from lidarplace.models.checkpoint import Checkpoint, load_checkpoint
from lidarplace.models.encoder import Description, Encoder, EncoderError, check_points
from lidarplace.scans.preprocess import voxel_downsample

BUNDLED = Path(__file__).resolve().parent / "weights"


class Preprocess(Config):
    """Steps 1-3 of the preprocessing (and the point budget of step 4): an encoder config's `preprocess`."""

    error: ClassVar[type[Exception]] = EncoderError
    unknown: ClassVar[str] = "unknown preprocess option(s) {keys}; expected some of {fields}"

    min_range: float = Field(1.0, description="metres: nearer points are left out")
    max_range: float = Field(60.0, description="metres: farther points are left out")
    presample: int = Field(32768, description="at most this many points are drawn at random (seeded) before the "
                                              "voxel downsampling, which bounds its cost on dense scans")
    voxel_size: float = Field(0.5, description="metres: the voxel of the downsampling (near and far, 16 or 128 "
                                               "beams, give similar densities)")
    max_voxels: int = Field(8192, description="at most this many voxel means are kept: the prepared cloud")
    points: int = Field(2048, description="points the network samples from the prepared cloud")
    seed: int = Field(0, description="seed of the random draws and of the initial weights")


PREPROCESS_DEFAULTS = Preprocess().model_dump(mode="json")


def with_defaults(model: type[Config], options: dict[str, Any]) -> dict[str, Any]:
    """`model`'s defaults with `options`, which it checks (an unknown one is refused, as `model.error`); the
    values stay as given, since a database's identity hashes them (1 and 1.0 hash apart)."""
    model(**options)
    return {**model().model_dump(mode="json"), **options}


def prepare_cloud(points: np.ndarray, preprocess: dict[str, Any]) -> np.ndarray:
    """Steps 1-3 of the preprocessing: the (M, 3) float32 prepared cloud of one scan. The scan is checked here
    (`check_points`), once; what follows trusts it."""
    xyz = check_points(points)
    if len(xyz) == 0:
        raise EncoderError("the scan has no finite points")
    # np.compress and np.take: a quarter and a third of the time of boolean and fancy indexing here
    squared = xyz[:, 0] * xyz[:, 0] + xyz[:, 1] * xyz[:, 1] + xyz[:, 2] * xyz[:, 2]
    inside = np.compress((squared >= preprocess["min_range"] ** 2) & (squared <= preprocess["max_range"] ** 2),
                         xyz, axis=0)
    if len(inside) == 0:
        raise EncoderError(f"the scan has no points between {preprocess['min_range']} and "
                           f"{preprocess['max_range']} m of the sensor")
    rng = np.random.default_rng(preprocess["seed"])
    if len(inside) > preprocess["presample"]:
        inside = np.take(inside, rng.choice(len(inside), preprocess["presample"], replace=False), axis=0)
    voxels = voxel_downsample(inside, preprocess["voxel_size"], check_input=False)  # checked by check_points
    if len(voxels) > preprocess["max_voxels"]:
        voxels = voxels[rng.choice(len(voxels), preprocess["max_voxels"], replace=False)]
    return voxels


class LearnedEncoder(Encoder):
    """A torch network behind the Encoder interface. Subclasses name the network and its defaults."""

    network_config: type[Config]  # the network's options (the config's `network`)
    preprocess_config: type[Config] = Preprocess
    view_options: tuple[str, ...] = ()  # preprocess options that any checkpoint of this encoder takes as given

    def __init__(self, checkpoint: str | Path | None = None, weights: str | None = None, device: str = "cpu",
                 **options: Any):
        loaded = self._load(checkpoint, weights)
        self.checkpoint_folder = None if checkpoint is None else str(Path(checkpoint).resolve())
        preprocess = dict(options.pop("preprocess", {}))
        view = {key: options.pop(key) if key in options else preprocess.pop(key)
                for key in self.view_options if key in options or key in preprocess}
        if loaded is not None:
            config = copy.deepcopy(loaded.config)
            self._check_config_keys(config, loaded.folder)
            # its own recorded config (a database's identity) is no change
            network = options.pop("network", config["network"])
            changed = sorted(options) + [key for key in sorted(set(network) | set(config["network"]))
                                         if network.get(key) != config["network"].get(key)]
            changed += [key for key in sorted(preprocess) if preprocess[key] != config["preprocess"].get(key)]
            if changed:
                raise EncoderError(f"options {', '.join(changed)} cannot change a trained {self.name} checkpoint; "
                                   "train a new one instead"
                                   + (f" (it takes {', '.join(self.view_options)})" if self.view_options else ""))
        else:
            config = {"preprocess": with_defaults(self.preprocess_config, preprocess),
                      "network": with_defaults(self.network_config, options), "weights": "random"}
        config["preprocess"] = self.with_view(config["preprocess"], view)
        super().__init__(config, None if loaded is None else loaded.weights)
        self.preprocess = config["preprocess"]
        with torch.random.fork_rng():
            torch.manual_seed(self.preprocess["seed"])
            self.network = self.build_network(config["network"])
        if loaded is not None:
            self.load_weights(loaded.state_dict(), loaded.folder)
        self.device = torch.device(device)
        self.network.to(self.device).eval()

    @property
    def identity(self) -> dict[str, Any]:
        """With the folder of a `checkpoint` given, so that a database's manifest names it (its weights are in the
        config hash already)."""
        identity = super().identity
        return identity if self.checkpoint_folder is None else {**identity, "checkpoint": self.checkpoint_folder}

    def with_view(self, preprocess: dict[str, Any], view: dict[str, Any]) -> dict[str, Any]:
        """The preprocess config with the view options given (encoders with view options override this)."""
        return preprocess

    def _load(self, checkpoint, weights) -> Checkpoint | None:
        if weights not in (None, "random", "bundled"):
            raise EncoderError(f"weights must be 'random' or 'bundled', got {weights!r}")
        if checkpoint is not None:
            if weights is not None:
                raise EncoderError("give either a checkpoint or weights=..., not both")
            return load_checkpoint(checkpoint, self.name)
        if weights == "random":
            return None
        if (BUNDLED / self.name).is_dir():
            return load_checkpoint(BUNDLED / self.name, self.name)
        raise EncoderError(f"encoder {self.name!r} has no bundled weights in this installation; pass "
                           f"checkpoint=FOLDER (from `lidarplace train`) or weights='random' for an untrained model")

    def _check_config_keys(self, config: dict[str, Any], source: str | Path) -> None:
        for part, model in (("network", self.network_config), ("preprocess", self.preprocess_config)):
            defaults = model.model_fields
            missing = sorted(set(defaults) - set(config[part]))
            unknown = sorted(set(config[part]) - set(defaults) - set(self.view_options))
            if missing or unknown:
                found = "; ".join(text for text in (missing and f"it lacks {', '.join(missing)}",
                                                    unknown and f"{self.name} has no {', '.join(unknown)}") if text)
                raise EncoderError(f"{source}: its {part} config does not fit {self.name} version {self.version} "
                                   f"({found}); it was written by another version: train it again")

    def load_weights(self, state: dict[str, torch.Tensor], source: str | Path) -> None:
        """Load trained weights into the network, or say that they were written for another version of it."""
        try:
            self.network.load_state_dict(state)
        except RuntimeError as error:
            detail = " ".join(line.strip() for line in str(error).splitlines()[1:])
            raise EncoderError(f"{source}: its weights do not fit the network of {self.name} version {self.version} "
                               f"({detail}); they were written by another version or for another config: "
                               "train them again") from None

    @abstractmethod
    def build_network(self, network: dict[str, Any]) -> nn.Module:
        """The torch module (for this encoder's preprocessing); its forward takes the collated batch and returns a
        dict with 'descriptor'."""

    @abstractmethod
    def network_inputs(self, cloud: np.ndarray, seed: int) -> dict[str, np.ndarray]:
        """Step 4: the arrays of one sample from its prepared cloud (from `prepare_cloud`, so not checked again)."""

    @property
    def dim(self) -> int:
        return int(self.config["network"]["dim"])

    def prepare(self, points: np.ndarray) -> np.ndarray:
        return prepare_cloud(points, self.preprocess)

    def collate(self, samples: Sequence[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
        return {key: torch.from_numpy(np.stack([sample[key] for sample in samples])).to(self.device)
                for key in samples[0]}

    def describe_batch(self, clouds: Sequence[np.ndarray]) -> list[Description]:
        return self.describe_prepared([self.prepare(points) for points in clouds])

    def describe_prepared(self, prepared: Sequence[np.ndarray]) -> list[Description]:
        """Descriptions of prepared clouds (step 4 and the forward pass) with the network in its current mode."""
        samples = [self.network_inputs(cloud, self.preprocess["seed"]) for cloud in prepared]
        with torch.inference_mode():
            output = self.network(self.collate(samples))
        vectors = output["descriptor"].float().cpu().numpy()
        payloads = self.payloads(output) if self.reranks else [None] * len(vectors)
        return [Description(vector=vector, payload=payload) for vector, payload in zip(vectors, payloads, strict=True)]

    def payloads(self, output: dict[str, Any]) -> list[np.ndarray]:
        """Per scan of a batch, what `rerank` compares (encoders that re-rank override this)."""
        raise NotImplementedError(f"encoder {self.name!r} keeps no payload")

    def describe(self, points: np.ndarray) -> Description:
        return self.describe_batch([points])[0]

    def trainable_copy(self) -> nn.Module:
        """A copy of the network to train, leaving this encoder's weights untouched."""
        return copy.deepcopy(self.network).train()

    @property
    def parameter_count(self) -> int:
        return sum(parameter.numel() for parameter in self.network.parameters())
