"""The default registration confidence (`lidarplace.localisation.verify.DEFAULT_CONFIDENCE`): a logistic model of
encoder-independent features of a registration, fitted on simulated worlds of several sensors, and its
reliability on other worlds.

Each world (`WORLDS`: seeds 31-39 fit the model, 41-43 check it; the scoring seeds 9900-9999 are never used
here) is simulated with two sessions of `--frames` frames; a database is built from session 00 with the
defaults (bspr, re-ranked) and keeps place scans, uncalibrated as a new user's is. Every frame of session 01
is located registering all of its `--verify-top` best places (of 20 retrieved) and, as `lidarplace calibrate`
does, its hardest negative (the best-ranked retrieved place at least 20 m away). A registration is right when
the query's world pose it gives is within 2 m and 5 deg of the truth, the product's one definition
(`Tolerance`). Each world's registrations are cached in OUT/WORLD/registrations.npz.

Prints the fitted coefficients (to paste into verify.py), then on the check worlds: a reliability table of the
registrations (confidence bins, count, share right); per world and verification rule (the fitness/peak rule
alone, with the model's probability >= DEFAULT_MIN_PROBABILITY too as `verify` does, or a probability >= 0.9
alone), the answer a query gets (the first of its top places that the rule verifies): the shares of queries
whose answer is right, wrong and has a confidence of at least 0.9, and the share of those right; and what a
database calibration (`lidarplace calibrate`'s model and 99%-precision threshold, fitted on the even frames and
judged on the odd ones at 2 m / 5 deg) gives when its candidates are labelled right at 1 m or at 2 m.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/registration_confidence.py --out var/bench/confidence \
        [--frames 120] [--verify-top 3] [--threads 1]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.special import expit
from sklearn.linear_model import LogisticRegression

from lidarplace.evaluation.pose import reliability
from lidarplace.index.build import build_database
from lidarplace.index.database import PlaceDatabase
from lidarplace.localisation.calibrate import Tolerance, fit_calibration, with_hard_negatives
from lidarplace.localisation.locate import LocaliseConfig, Localiser, database_encoder
from lidarplace.localisation.place_scans import PlaceScans, keep_place_scans
from lidarplace.localisation.verify import (
    DEFAULT_CONFIDENCE,
    DEFAULT_MIN_PROBABILITY,
    Calibration,
    RegistrationConfig,
    confidence_features,
    default_probability,
    uncalibrated_confidence,
)
from lidarplace.models.encoder import get_encoder
from lidarplace.scans.poses import pose_errors
from lidarplace.scans.sequence import open_sequence
from lidarplace.scans.synthetic import simulate

# (world, seed, sensor): every sensor and every world type among the fitting worlds, the check worlds apart
FIT = [("urban", 31, "hdl64"), ("campus", 32, "vlp16"), ("forest", 33, "os1-64"), ("urban", 34, "livox-avia"),
       ("campus", 35, "hdl64"), ("forest", 36, "vlp16"), ("urban", 37, "os1-64"), ("campus", 38, "livox-avia"),
       ("forest", 39, "hdl64")]
CHECK = [("urban", 41, "vlp16"), ("campus", 42, "os1-64"), ("forest", 43, "livox-avia")]
WORLDS = FIT + CHECK
CONFIDENT = 0.9


def registrations(out: Path, world: str, seed: int, sensor: str, frames: int, verify_top: int) -> dict:
    """Every registration of the world's query session: features, errors, which query, rank, hard negative."""
    folder = out / f"{world}-{seed}-{sensor}"
    cached = folder / "registrations.npz"
    if cached.is_file():
        return dict(np.load(cached))
    sim, db = folder / "sim", folder / "db"
    if not (sim / "world.json").is_file():
        simulate(world, seed, 2, frames, sensor, sim, progress=False)
    if not (db / "manifest.json").is_file():
        build_database(sim / "00", db, get_encoder("bspr"))
        keep_place_scans(db, sim / "00")
    query = open_sequence(sim / "01")
    config = RegistrationConfig()
    with PlaceDatabase.open(db) as database:
        localiser = Localiser(database, database_encoder(database), calibration=Calibration(),
                              config=LocaliseConfig(register_all=True), registration=config)
        located = localiser.locate_sequence(query, None, top_n=20, verify_top=verify_top)
    retrieved = [len(answer.verification.candidates) for answer in located]
    located = with_hard_negatives(located, query, list(range(len(query))), PlaceScans(db), Tolerance(), config)
    rows = []
    for frame, (answer, first) in enumerate(zip(located, retrieved, strict=True)):
        for rank, candidate in enumerate(answer.verification.candidates):
            if candidate.world_T_query is None:
                continue
            position, rotation = pose_errors(candidate.world_T_query[None], query.poses[frame][None])
            rows.append([*confidence_features(candidate.registration, config), candidate.match.distance,
                         position[0], np.degrees(rotation[0]), frame, rank, rank >= first])
    table = np.asarray(rows, np.float64)
    names = ("fitness", "peak", "rmse_ratio", "distance", "position_m", "rotation_deg", "frame", "rank",
             "negative")
    samples = {name: table[:, i] for i, name in enumerate(names)} | {"queries": np.array(len(query))}
    np.savez(cached, **samples)
    return samples


def features(samples: dict) -> np.ndarray:
    return np.stack([samples["fitness"], samples["peak"], samples["rmse_ratio"]], axis=1)


def right(samples: dict, metres: float = 2.0) -> np.ndarray:
    return (samples["position_m"] <= metres) & (samples["rotation_deg"] <= 5.0)


def reliability_lines(confidence: np.ndarray, correct: np.ndarray) -> list[str]:
    lines = [f"  {'confidence':<12} {'count':>6} {'right':>7}"]
    for row in reliability(confidence, correct):
        share = "      -" if row["right"] is None else f"{row['right']:7.3f}"
        lines.append(f"  [{row['low']:.1f}, {row['high']:.1f}{']' if row['high'] == 1 else ')'} {row['count']:6d} "
                     f"{share}")
    return lines


def answers(samples: dict, probability: np.ndarray, verified: np.ndarray) -> tuple[float, float, float, float]:
    """Each query's answer under a verification rule (`verified`, one per registration): its first verified
    retrieved place. Shares of all queries: right, wrong, with a confidence >= CONFIDENT; and the share of those
    right."""
    queries, correct = int(samples["queries"]), right(samples)
    chosen = []
    for frame in range(queries):
        mine = np.flatnonzero((samples["negative"] == 0) & (samples["frame"] == frame) & verified)
        if len(mine):
            chosen.append(mine[np.argmin(samples["rank"][mine])])
    chosen = np.asarray(chosen, int)
    confident = probability[chosen] >= CONFIDENT
    return (correct[chosen].sum() / queries, (~correct[chosen]).sum() / queries, confident.sum() / queries,
            correct[chosen][confident].mean() if confident.any() else float("nan"))


def database_calibration(samples: dict, metres: float) -> tuple[float, float, int]:
    """`lidarplace calibrate`'s model fitted on the even frames with candidates labelled right at `metres`,
    judged on the odd frames at 2 m / 5 deg: (precision, recall, accepted) of its 99%-precision threshold."""
    even = samples["frame"] % 2 == 0
    database_features = np.stack([samples["fitness"], samples["rmse_ratio"], samples["distance"]], axis=1)
    top1 = even & (samples["rank"] == 0)  # the descriptor threshold's samples, not judged here
    fit = {"features": database_features[even], "correct": right(samples, metres)[even],
           "top1_distance": samples["distance"][top1], "top1_right": samples["position_m"][top1] <= 3.0}
    calibration = fit_calibration(fit)
    score = expit(database_features[~even] @ np.asarray(calibration.coefficients) + calibration.intercept)
    accepted = score >= calibration.confidence_threshold
    truth = right(samples)[~even]
    return float(truth[accepted].mean()) if accepted.any() else 1.0, float(accepted[truth].mean()), \
        int(accepted.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--verify-top", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    found = {}
    for world, seed, sensor in WORLDS:
        found[(world, seed, sensor)] = registrations(args.out, world, seed, sensor, args.frames, args.verify_top)
        print(f"{world}-{seed}-{sensor}: {len(found[(world, seed, sensor)]['fitness'])} registrations", flush=True)
    fitting = [found[w] for w in FIT]
    model = LogisticRegression(C=10.0).fit(np.concatenate([features(s) for s in fitting]),
                                           np.concatenate([right(s) for s in fitting]))
    fitted = (float(model.intercept_[0]), *(float(c) for c in model.coef_[0]))
    print(f"fitted on {len(FIT)} worlds, {sum(len(s['fitness']) for s in fitting)} registrations: "
          f"DEFAULT_CONFIDENCE = ({', '.join(f'{c:.3f}' for c in fitted)})  # intercept, fitness, peak, rmse ratio")
    print(f"in verify.py now: ({', '.join(f'{c:.3f}' for c in DEFAULT_CONFIDENCE)}); the rest uses those")
    checking = [found[w] for w in CHECK]
    probability = {w: np.array([default_probability(f) for f in features(found[w])]) for w in WORLDS}
    print(f"check worlds ({', '.join(f'{w}-{s}-{n}' for w, s, n in CHECK)}), every registration:")
    print("\n".join(reliability_lines(np.concatenate([probability[w] for w in CHECK]),
                                      np.concatenate([right(s) for s in checking]))))
    print("each query's answer (shares of the queries: right, wrong, confidence >= 0.9, and of those the share "
          "right), verified by the fitness/peak rule alone, with the default model's probability >= "
          f"{DEFAULT_MIN_PROBABILITY} too (the default), and by a probability >= {CONFIDENT} alone")
    calibration = Calibration()
    for world in WORLDS:
        samples, p = found[world], probability[world]
        alone = np.array([uncalibrated_confidence(f, k) >= calibration.confidence_threshold
                          for f, k in zip(samples["fitness"], samples["peak"], strict=True)])
        both = np.array([calibration.verifies(uncalibrated_confidence(f, k), q)
                         for f, k, q in zip(samples["fitness"], samples["peak"], p, strict=True)])
        print(f"  {'-'.join(map(str, world)):<22} {'check' if world in CHECK else 'fit':<5} "
              + "   ".join("{:.3f} {:.3f} {:.3f} {:.3f}".format(*answers(samples, p, rule))
                         for rule in (alone, both, p >= CONFIDENT)))
    print("a database calibration on the check worlds (fitted on even frames, judged on odd ones at 2 m / 5 deg), "
          "labelled at 1 m, then 2 m: precision, recall (accepted)")
    for world in CHECK:
        print(f"  {'-'.join(map(str, world)):<22} " + "   ".join(
            f"{precision:.3f}, {recall:.3f} ({accepted})"
            for precision, recall, accepted in (database_calibration(found[world], metres) for metres in (1.0, 2.0))))


if __name__ == "__main__":
    main()
