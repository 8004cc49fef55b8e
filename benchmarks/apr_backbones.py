"""The APR's point backbones, PointNet++ and RandLALoc's, at the `cpu` preset's other sizes: milliseconds to
prepare one scan's points and groups (what the training cache holds) and milliseconds of one training step
(forward, loss, backward, Adam) on a batch of scans, median of the steps after the first.

    .venv/bin/python benchmarks/apr_backbones.py --sequence var/apr/urban-9701/00 [--scans 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from lidarplace.models.apr import AprNet, batch_groups, prepare_inputs, sample_groups
from lidarplace.models.apr_config import BACKBONES, preset
from lidarplace.scans.sensor_inference import infer_sensor
from lidarplace.scans.sequence import open_sequence


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sequence", type=Path, required=True)
    parser.add_argument("--scans", type=int, default=16, help="the batch")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sequence = open_sequence(args.sequence)
    sensor = infer_sensor(sequence)
    clouds = [sequence.read(frame).points for frame in range(min(args.scans, len(sequence)))]
    print(f"{len(clouds)} scans of {args.sequence}, {args.threads} threads, no place token")
    for backbone in BACKBONES:
        config = preset("cpu", point_backbone=backbone, place_encoder="", sensor=sensor)
        started = time.perf_counter()
        inputs = [prepare_inputs(cloud, config) for cloud in clouds]
        groups = [sample_groups(points, config) for points, _ in inputs]
        prepare_ms = 1e3 * (time.perf_counter() - started) / len(clouds)
        torch.manual_seed(0)
        net = AprNet(config)
        optimiser = torch.optim.Adam(net.parameters())
        points = torch.as_tensor(np.stack([i[0] for i in inputs]))
        images = torch.as_tensor(np.stack([i[1] for i in inputs]))
        batched, target, seconds = batch_groups(groups), torch.zeros(len(clouds), 6), []
        for _ in range(args.steps):
            started = time.perf_counter()
            loss = net.loss(net(points, images, batched), target)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            seconds.append(time.perf_counter() - started)
        step_ms = 1e3 * np.median(seconds[1:])
        print(f"{backbone:>11}: prepare {prepare_ms:6.1f} ms a scan, training step {step_ms:7.1f} ms (batch "
              f"{len(clouds)}), {sum(p.numel() for p in net.parameters()) / 1e6:.2f} M parameters")


if __name__ == "__main__":
    main()
