"""The training loop: sampled pair batches, metric loss, validation recall@1 each epoch, checkpoints, resume.

Each step draws `batch_size // 2` anchors among the frames that have a positive and one positive per anchor,
preferring a revisit (another session, or more than `revisit_gap` seconds away) when the anchor has one.
With `nearby_negatives`, half the anchors are drawn at random and each of the others lies just beyond the
negative radius of one of them (between one and two radii, same world): without such pairs a batch of
random frames holds no negative closer than tens of metres, and the descriptor never learns to tell a place
from the one a few metres down the road. With `one_world_batches` every batch's anchors come from one world
(drawn in proportion to its frames), so that its negatives are the places of the same world that look alike
(other blocks of the same city) rather than other worlds, which are easy to tell apart.
Positives are frames of the same world closer than `positive_radius`, negatives those farther than
`negative_radius` or in another world; the loss sees every pair of the batch. Every draw and augmentation
comes from a generator seeded with (seed, epoch), so a resumed run continues as the uninterrupted one would.

The loss is the metric loss on the descriptor, plus `branch_weight` times it on each branch's own
descriptor, plus `match_weight` times a triplet loss on the match maps of an encoder that re-ranks (bspr);
`coarse_weight` adds all of that again with the coarse radii (positives closer than 25 m, pnv's evaluation
radius; negatives beyond 50 m, as in PointNetVLAD's training tuples), so that a place some metres from
every database frame still ranks nearby places above distant ones: the fine radii alone push a place 10 m
away as far as one 1 km away. `ordered_weight` adds `ordered_triplets` on the descriptor and the match maps:
of two frames of the anchor's world, the one at least `ordered_gap` metres nearer (and within the coarse
positive radius) must be nearer in the descriptor, which the coarse radii leave open between 25 and 50 m.
With `average_decay`, an exponential moving average of the weights is what is validated and saved. With an
`init` checkpoint, `anchor_weight` adds the squared distance of the weights from its own (L2-SP).

After each epoch the network encodes the validation frames (without augmentation) and recall@1 is scored
with `lidarplace.evaluation` (`validation_protocol` across the sessions of each world, or `kitti-logg3d`
inside a world with one session), re-ranked as at query time when the encoder re-ranks (and then also by
the cosine alone), or a caller's `validate(encoder)` gives the epoch's figures and its `score`; the checkpoint
folder `out` then holds the last epoch, `out/best` the best recall@1 (or score), `out/history.json` and
`out/training.png` the loss and recall curves. With `patience`, training stops once that many epochs in a row
brought no better score.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from lidarplace.evaluation.encoding import encoder_search
from lidarplace.evaluation.protocols import get_protocol
from lidarplace.evaluation.scoring import Session, evaluate_session_pairs, evaluate_within_sequence
from lidarplace.index.database import RERANK_CANDIDATES
from lidarplace.models.checkpoint import load_checkpoint, save_checkpoint
from lidarplace.models.encoder import get_encoder
from lidarplace.models.learned import LearnedEncoder
from lidarplace.training.config import TrainConfig
from lidarplace.training.data import FrameSet, TrainingDataError, load_frames
from lidarplace.training.losses import LOSSES, aligned_distances, aligned_triplet, ordered_triplets

STATE_FILE = "train_state.pt"


def pair_geometry(frames: FrameSet, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, B) metres between the frames of a batch, and whether they share a world."""
    positions = frames.positions[index]
    distance = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    return distance, frames.world[index][:, None] == frames.world[index][None]


def pair_masks(frames: FrameSet, index: np.ndarray, positive_radius: float,
               negative_radius: float) -> tuple[np.ndarray, np.ndarray]:
    distance, same_world = pair_geometry(frames, index)
    different_frame = index[:, None] != index[None]
    positive = same_world & (distance < positive_radius) & different_frame
    negative = ~same_world | (distance > negative_radius)
    return positive, negative


class PairSampler:
    def __init__(self, frames: FrameSet, positive_radius: float, revisit_gap: float,
                 negative_radius: float | None = None, one_world: bool = False, balanced_worlds: bool = False):
        self.positives: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * len(frames)
        self.revisits: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * len(frames)
        for world in np.unique(frames.world):
            members = np.flatnonzero(frames.world == world)
            tree = cKDTree(frames.positions[members])
            for row, found in zip(members, tree.query_ball_point(frames.positions[members], positive_radius),
                                  strict=True):
                found = members[np.array(found, dtype=np.int64)]
                found = found[(found != row)
                              & (np.linalg.norm(frames.positions[found] - frames.positions[row], axis=1)
                                 < positive_radius)]
                revisit = (frames.session[found] != frames.session[row]) | (
                    np.abs(frames.times[found] - frames.times[row]) > revisit_gap)
                self.positives[row], self.revisits[row] = found, found[revisit]
        self.anchors = np.array([row for row, found in enumerate(self.positives) if len(found)], dtype=np.int64)
        if len(self.anchors) == 0:
            raise TrainingDataError("training sequences", f"no frame has another within {positive_radius} m; "
                                    "expected sequences with poses a few metres apart")
        self.nearby = None if negative_radius is None else self._nearby_anchors(frames, negative_radius)
        anchor_world = frames.world[self.anchors]
        self.world_anchors = ([np.flatnonzero(anchor_world == world) for world in np.unique(anchor_world)]
                              if one_world else [np.arange(len(self.anchors))])
        sizes = np.array([1 if balanced_worlds else len(members) for members in self.world_anchors], dtype=float)
        self.world_shares = sizes / sizes.sum()  # how often each world's anchors make a batch

    def _nearby_anchors(self, frames: FrameSet, radius: float) -> list[np.ndarray]:
        """Per anchor (by position in `anchors`), the anchors of its world between `radius` and 2 `radius`."""
        positions, world = frames.positions[self.anchors], frames.world[self.anchors]
        tree = cKDTree(positions)
        nearby = []
        for row, found in enumerate(tree.query_ball_point(positions, 2 * radius)):
            found = np.array(found, dtype=np.int64)
            far_enough = np.linalg.norm(positions[found] - positions[row], axis=1) > radius
            nearby.append(found[far_enough & (world[found] == world[row])])
        return nearby

    @property
    def revisit_count(self) -> int:
        return sum(len(found) > 0 for found in self.revisits)

    def batch(self, size: int, rng: np.random.Generator) -> np.ndarray:
        count = size // 2
        pool = self.world_anchors[0]
        if len(self.world_anchors) > 1:
            pool = self.world_anchors[rng.choice(len(self.world_anchors), p=self.world_shares)]
        if self.nearby is None:
            anchors = self.anchors[rng.choice(pool, count, replace=len(pool) < count)]
        else:
            seeds = rng.choice(pool, count - count // 2, replace=len(pool) < count - count // 2)
            near = [rng.choice(self.nearby[s]) if len(self.nearby[s]) else rng.integers(len(self.anchors))
                    for s in seeds[:count // 2]]
            anchors = self.anchors[np.concatenate([seeds, np.array(near, dtype=np.int64)])]
        partners = [rng.choice(self.revisits[a] if len(self.revisits[a]) else self.positives[a]) for a in anchors]
        return np.concatenate([anchors, np.array(partners, dtype=np.int64)])


def encode_frames(encoder: LearnedEncoder, clouds: list[np.ndarray],
                  batch_size: int = 16) -> tuple[np.ndarray, np.ndarray | None]:
    """Descriptors (and re-ranking payloads, for an encoder that re-ranks) of prepared clouds with the
    encoder's network as it is now (eval mode, no gradients)."""
    network = encoder.network
    was_training = network.training
    network.eval()
    descriptions = [description for start in range(0, len(clouds), batch_size)
                    for description in encoder.describe_prepared(clouds[start:start + batch_size])]
    network.train(was_training)
    vectors = np.stack([description.vector for description in descriptions])
    return vectors, np.stack([description.payload for description in descriptions]) if encoder.reranks else None


def validation_recalls(encoder: LearnedEncoder, frames: FrameSet, protocol_name: str,
                       queries_from: float = 0.0) -> dict[str, float]:
    """Mean recall@1 over the worlds of the validation frames, ranked as at query time (`recall_at_1`); for
    an encoder that re-ranks, also by the cosine of the descriptors alone (`cosine_recall_at_1`). A world of
    one session is scored with kitti-logg3d, its queries taken from `queries_from` seconds after its start."""
    vectors, payloads = encode_frames(encoder, frames.clouds)
    loop_protocol = get_protocol("kitti-logg3d", {"queries_from": queries_from})

    def search(query_rows: np.ndarray, db_rows: np.ndarray, rerank: bool):
        if not rerank:
            return None
        return encoder_search(encoder, (vectors[query_rows], payloads[query_rows]),
                              (vectors[db_rows], payloads[db_rows]), RERANK_CANDIDATES)

    def mean_recall(rerank: bool) -> float:
        recalls = []
        for world in np.unique(frames.world):
            session_ids = np.unique(frames.session[frames.world == world])
            if len(session_ids) > 1:
                rows = {frames.session_names[s]: np.flatnonzero(frames.session == s) for s in session_ids}
                sessions = [Session(name, vectors[found], frames.poses[found]) for name, found in rows.items()]
                result = evaluate_session_pairs(
                    sessions, get_protocol(protocol_name),
                    search_for=lambda db, query, rows=rows: search(rows[query.name], rows[db.name], rerank))
            else:
                found = np.flatnonzero(frames.session == session_ids[0])
                result = evaluate_within_sequence(vectors[found], frames.poses[found], frames.times[found],
                                                  loop_protocol, search(found, found, rerank))
            if result["recall_at_1"] is not None:
                recalls.append(result["recall_at_1"])
        return float(np.mean(recalls)) if recalls else float("nan")

    if payloads is None:
        return {"recall_at_1": mean_recall(False)}
    return {"recall_at_1": mean_recall(True), "cosine_recall_at_1": mean_recall(False)}


def _plot(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    epochs = [entry["epoch"] for entry in history]
    figure, loss_axis = plt.subplots(figsize=(6, 3.5))
    loss_axis.plot(epochs, [entry["loss"] for entry in history], "o-", color="tab:blue", label="training loss")
    loss_axis.set_xlabel("epoch")
    loss_axis.set_ylabel("loss", color="tab:blue")
    recall_axis = loss_axis.twinx()
    recall_axis.plot(epochs, [entry["recall_at_1"] for entry in history], "s-", color="tab:red", label="ranked")
    if all("cosine_recall_at_1" in entry for entry in history):
        recall_axis.plot(epochs, [entry["cosine_recall_at_1"] for entry in history], "s--", color="tab:orange",
                         label="cosine alone")
        recall_axis.legend(loc="lower right")
    recall_axis.set_ylabel("validation recall@1", color="tab:red")
    recall_axis.set_ylim(0, 1)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)


def _encoder(config: TrainConfig) -> LearnedEncoder:
    if config.init is not None:  # the checkpoint's own architecture and preprocessing: options are refused
        return get_encoder(config.encoder, checkpoint=config.init, device=config.device,
                           **({"preprocess": config.preprocess} if config.preprocess else {}), **config.network)
    return get_encoder(config.encoder, weights="random", device=config.device, preprocess=config.preprocess,
                       **config.network)


def _save(encoder: LearnedEncoder, folder: Path, config: TrainConfig, history: list[dict]) -> None:
    save_checkpoint(folder, encoder.name, {"preprocess": encoder.preprocess, "network": encoder.config["network"]},
                    encoder.network.state_dict(),
                    training={"config": json.loads(config.model_dump_json()), "history": history})


def train(config: TrainConfig, log: Callable[[str], None] = print,
          validate: Callable[[LearnedEncoder], dict] | None = None) -> dict:
    """Train (or resume training) an encoder; returns the history and where the checkpoints are. `validate`
    replaces the validation of `config.validation`: it scores the encoder after each epoch, its dict's `score`
    (higher is better) choosing the best epoch."""
    for name, positive, negative in (("", config.positive_radius, config.negative_radius),
                                     ("coarse-", config.coarse_positive_radius, config.coarse_negative_radius)):
        if negative < positive:
            raise TrainingDataError(f"--{name}negative-radius", f"{negative} m is below the {name}positive radius "
                                    f"{positive} m; expected negatives farther than positives")
    out = Path(config.out)
    state_path = out / STATE_FILE
    encoder = _encoder(config)
    history: list[dict] = []
    optimizer = torch.optim.AdamW(encoder.network.parameters(), lr=config.learning_rate,
                                  weight_decay=config.weight_decay)
    average = (AveragedModel(encoder.network, multi_avg_fn=get_ema_multi_avg_fn(config.average_decay),
                             use_buffers=True) if config.average_decay else None)
    start_epoch = 1
    if config.resume and state_path.is_file():
        state = torch.load(state_path, map_location=encoder.device, weights_only=False)
        live = state["network"] if "network" in state else load_checkpoint(out, config.encoder).state_dict()
        encoder.load_weights(live, state_path)
        if average is not None:
            average.load_state_dict(state["average"])
        optimizer.load_state_dict(state["optimizer"])
        history, start_epoch = state["history"], state["epoch"] + 1
        log(f"resuming {out} after epoch {state['epoch']}")
    cache = config.cache or out / "cache"
    frames = load_frames(config.sequences, encoder, cache, config.progress)
    validation = load_frames(config.validation, encoder, cache, config.progress) if config.validation else frames
    if validate is None:
        def validate(encoder: LearnedEncoder) -> dict:
            recalls = validation_recalls(encoder, validation, config.validation_protocol,
                                         config.validation_queries_from)
            return {**recalls, "score": recalls["recall_at_1"]}
    anchor = {name: value.detach().clone() for name, value in encoder.network.named_parameters()} \
        if config.anchor_weight and config.init is not None else None
    sampler = PairSampler(frames, config.positive_radius, config.revisit_gap,
                          config.negative_radius if config.nearby_negatives else None, config.one_world_batches,
                          config.balanced_worlds)
    log(f"{len(frames)} training frames ({len(sampler.anchors)} with a positive, {sampler.revisit_count} with a "
        f"revisit), {len(validation)} validation frames, {encoder.parameter_count} parameters")
    loss_function = LOSSES[config.loss]
    options = {"margin": config.margin} if config.loss == "triplet" else {}
    periodic_maps = getattr(encoder, "fov_deg", 360.0) == 360  # match maps of a narrow view do not wrap around
    augmentation = config.augmentation
    if not periodic_maps and (augmentation.yaw or augmentation.flip):
        augmentation = augmentation.model_copy(update={"yaw": False, "flip": 0.0})
        log(f"a {encoder.fov_deg:g} degree field of view: no random yaw or flips (they would turn the view away "
            "from the scan's points)")

    def batch_loss(output: dict, masks: tuple[np.ndarray, np.ndarray]) -> torch.Tensor:
        positive, negative = (torch.from_numpy(mask).to(encoder.device) for mask in masks)
        loss = loss_function(output["descriptor"], positive, negative, **options)
        for branch in output["branches"]:
            loss = loss + config.branch_weight * loss_function(branch, positive, negative, **options)
        if "match" in output and config.match_weight:
            loss = loss + config.match_weight * aligned_triplet(output["match"], positive, negative, config.margin,
                                                                periodic_maps)
        return loss

    def ordered_loss(output: dict, index: np.ndarray) -> torch.Tensor:
        metres, same_world = (torch.from_numpy(array).to(encoder.device) for array in pair_geometry(frames, index))
        terms = [torch.cdist(output["descriptor"], output["descriptor"])]
        if "match" in output and config.match_weight:
            terms.append(aligned_distances(output["match"], periodic_maps))
        return sum(ordered_triplets(distance, metres, same_world, config.coarse_positive_radius, config.ordered_gap,
                                    config.ordered_margin) for distance in terms)

    encoder.network.train()
    for epoch in range(start_epoch, config.epochs + 1):
        rng = np.random.default_rng([config.seed, epoch])
        torch.manual_seed(config.seed * 100003 + epoch)
        losses = []
        for _ in tqdm(range(config.steps_per_epoch), desc=f"epoch {epoch}/{config.epochs}", unit="step",
                      disable=not config.progress, leave=False):
            index = sampler.batch(config.batch_size, rng)
            samples = [encoder.network_inputs(augmentation(frames.clouds[i], rng), int(rng.integers(2**31)))
                       for i in index]
            output = encoder.network(encoder.collate(samples))
            loss = batch_loss(output, pair_masks(frames, index, config.positive_radius, config.negative_radius))
            if config.coarse_weight:
                loss = loss + config.coarse_weight * batch_loss(
                    output, pair_masks(frames, index, config.coarse_positive_radius, config.coarse_negative_radius))
            if config.ordered_weight:
                loss = loss + config.ordered_weight * ordered_loss(output, index)
            if anchor is not None:
                loss = loss + config.anchor_weight * sum(
                    (value - anchor[name]).square().sum() for name, value in encoder.network.named_parameters())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if average is not None:
                average.update_parameters(encoder.network)
            losses.append(float(loss.detach()))
        live = None
        if average is not None:  # validate and save the averaged weights, train on with the live ones
            live = {name: value.clone() for name, value in encoder.network.state_dict().items()}
            encoder.network.load_state_dict(average.module.state_dict())
        recalls = validate(encoder)
        score = recalls["score"]
        history.append({"epoch": epoch, "loss": float(np.mean(losses)), **recalls})
        cosine = f" (cosine alone {recalls['cosine_recall_at_1']:.3f})" if "cosine_recall_at_1" in recalls else ""
        log(f"epoch {epoch}: loss {history[-1]['loss']:.4f}, validation recall@1 {recalls['recall_at_1']:.3f}"
            f"{cosine}" + ("" if score == recalls["recall_at_1"] else f", score {score:.3f}"))
        scored = [entry.get("score", entry["recall_at_1"]) for entry in history]
        scored = [value for value in scored if np.isfinite(value)]
        if not (out / "best").is_dir() or (np.isfinite(score) and score >= max(scored)):
            _save(encoder, out / "best", config, history)
        _save(encoder, out, config, history)
        state = {"optimizer": optimizer.state_dict(), "epoch": epoch, "history": history}
        if average is not None:
            encoder.network.load_state_dict(live)
            state |= {"network": live, "average": average.state_dict()}
        torch.save(state, state_path)
        (out / "history.json").write_text(json.dumps(history, indent=2) + "\n")
        _plot(history, out / "training.png")
        if config.patience and len(scored) - 1 - int(np.argmax(scored)) >= config.patience:  # ties are no better
            log(f"no better validation score in {config.patience} epochs: stopping after epoch {epoch}")
            break
    return {"out": str(out), "best": str(out / "best"), "history": history}
