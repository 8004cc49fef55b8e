"""Milliseconds per scan (preprocessing and forward pass) of each encoder on CPU, at batch 1 and 16 (`--batch`).

Scans: the four real KITTI 00 fixtures (HDL-64E, about 120k points each), each also rotated by three yaws,
so a batch of up to 16 holds different clouds. The first encoder (ScanContext) is the baseline; each one's time is
also printed as a ratio to it. For an encoder that re-ranks, also the milliseconds to re-rank 10 candidates.
Learned encoders use their bundled weights when installed, else random weights (the speed is the same); an
encoder is NAME or NAME=CHECKPOINT_FOLDER, either followed by encoder options (`bspr,fov_deg=70.4`).
Run: `.venv/bin/python benchmarks/encode_speed.py [--threads 2] [--repeats 5] [--batch 16] [--encoders SPEC...]`; with
`LIDARPLACE_KEEP_FREED_MEMORY=0` in the environment, with glibc's own malloc thresholds (`lidarplace.models.allocator`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from lidarplace.clients.options import encoder_spec
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.models.encoder import EncoderError, get_encoder
from lidarplace.models.learned import LearnedEncoder
from lidarplace.scans.io import read_scan

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "kitti00"


def scans() -> list[np.ndarray]:
    clouds = []
    for path in sorted(FIXTURES.glob("*.bin")):
        points = read_scan(path).points
        for yaw in (0.0, 0.7, 2.1, -1.9):
            c, s = np.cos(yaw), np.sin(yaw)
            rotated = points.copy()
            rotated[:, 0], rotated[:, 1] = c * points[:, 0] - s * points[:, 1], s * points[:, 0] + c * points[:, 1]
            clouds.append(rotated)
    return clouds


def encoder_named(spec: str):
    """The encoder of a spec and where its weights come from; a plain name without bundled weights gets random
    ones."""
    name, options = encoder_spec(spec)
    try:
        encoder = get_encoder(name, **options)
    except EncoderError:
        if options:
            raise
        return get_encoder(name, weights="random"), "random"
    return encoder, options.get("weights") or ("checkpoint" if "checkpoint" in options else "bundled")


def best_ms(run, repeats: int) -> float:
    run()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return min(times) * 1000.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=16, choices=range(2, 17), metavar="2..16",
                        help="the size of the batched column")
    parser.add_argument("--encoders", nargs="+", default=["scancontext", "bspr", "logpr"],
                        help="the first is the baseline of the ratios")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    clouds = scans()
    batched = clouds[:args.batch]
    print(f"torch threads {args.threads}; {len(clouds)} scans of {np.mean([len(c) for c in clouds]):.0f} points "
          f"on average; best of {args.repeats} runs; freed memory kept: {'yes' if keep_freed_memory() else 'no'}")
    width = max(12, *(len(spec) + 2 for spec in args.encoders))
    print(f"{'encoder':<{width}}{'weights':<11}{'parameters':>11}{'batch 1 ms':>12}{'prepare ms':>12}"
          f"{f'batch {args.batch} ms/scan':>18}{'vs ' + args.encoders[0]:>16}{'rerank 10 ms':>14}")
    baseline = None
    for name in args.encoders:
        encoder, weights = encoder_named(name)
        single = best_ms(lambda encoder=encoder: encoder.describe_batch(clouds[:1]), args.repeats)
        batch = best_ms(lambda encoder=encoder: encoder.describe_batch(batched), args.repeats) / len(batched)
        if isinstance(encoder, LearnedEncoder):
            prepare = best_ms(lambda encoder=encoder: encoder.prepare(clouds[0]), args.repeats)
            parameters = encoder.parameter_count
        else:
            prepare, parameters, weights = float("nan"), 0, "-"
        rerank = float("nan")
        if encoder.reranks:
            payloads = np.stack([d.payload for d in encoder.describe_batch(clouds[:11])])
            rerank = best_ms(lambda encoder=encoder, p=payloads: encoder.rerank(p[0], p[1:]), args.repeats)
        baseline = single if baseline is None else baseline
        print(f"{name:<{width}}{weights:<11}{parameters:>11,}{single:>12.1f}{prepare:>12.1f}{batch:>18.1f}"
              f"{single / baseline:>15.1f}x{rerank:>14.2f}")


if __name__ == "__main__":
    main()
