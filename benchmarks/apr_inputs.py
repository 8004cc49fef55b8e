"""What the APR's cache saves a training step: the inputs of a batch of scans built from the raw scans (read,
crop, SSDA, farthest-point sampling, grouping, range image, place descriptor) against the same from the
prepared views (SSDA and the range image only), in the same run.

    .venv/bin/python benchmarks/apr_inputs.py --sequence var/apr/campus-9102/00 [--batch 16] [--threads 2]

The sequence is prepared first if the cache (DATA/cache/apr, or --cache) lacks it; that time is not counted.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from lidarplace.models.apr import prepare_inputs, sample_groups
from lidarplace.models.pose_common import PoseNormalisation, place_descriptors
from lidarplace.scans.preprocess import crop_range
from lidarplace.scans.sequence import open_sequence
from lidarplace.training.apr import TrainingConfig, _batch, augment, augmentation_transform, prepare_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", required=True)
    parser.add_argument("--cache", default=None)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = TrainingConfig()
    model = config.model
    prepared = prepare_sequence(args.sequence, model, config.lti_offsets, args.cache)
    sequence = open_sequence(args.sequence)
    normalisation = PoseNormalisation.of(sequence.poses)
    rng = np.random.default_rng(0)

    def from_scans(frames) -> None:
        for frame in frames:
            cloud = crop_range(sequence.read(int(frame)).points, 0.0, model.max_range)
            cloud, _ = augment(cloud, sequence.poses[frame], augmentation_transform(rng, config.augmentation))
            points, _ = prepare_inputs(cloud, model)
            sample_groups(points, model)
            place_descriptors([cloud], model)

    def from_cache(frames) -> None:
        _batch([(prepared, int(view)) for view in frames], config, rng, normalisation, "cpu")

    seconds = {}
    for name, build, count in (("raw scans", from_scans, len(sequence)), ("cache", from_cache, len(prepared.points))):
        start = time.perf_counter()
        for _ in range(args.repeats):
            build(rng.integers(0, count, args.batch))
        seconds[name] = (time.perf_counter() - start) / args.repeats
    print(f"inputs of a batch of {args.batch} (default config, {args.threads} threads): "
          f"from the raw scans {seconds['raw scans']:.2f} s, from the cache {seconds['cache']:.3f} s "
          f"({seconds['raw scans'] / seconds['cache']:.0f}x)")


if __name__ == "__main__":
    main()
