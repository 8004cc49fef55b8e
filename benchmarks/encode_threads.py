"""Milliseconds of one bspr `describe` on a process's main thread against a second thread, as the service runs it.

Each case runs in a fresh process (OpenMP's thread teams live as long as the process):
- `main`: the encoder built and run on the main thread, `--threads` torch threads;
- `second thread`: the main thread builds the encoder and encodes once with `--threads` torch threads, then a
  second thread encodes (what the service did before `lidarplace.service.threads`);
- `second thread, service policy`: the same with the service's thread policy (`lidarplace.service.threads`:
  its OpenMP defaults and one torch thread by default, `--threads` on the encoding thread only).

Run: `.venv/bin/python benchmarks/encode_threads.py [--threads 2] [--rounds 3]` on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time

import numpy as np

from lidarplace.models.allocator import keep_freed_memory
from lidarplace.service.threads import OPENMP_DEFAULTS

CASES = ("main", "second thread", "second thread, service policy")


def run_case(case: str, threads: int, repeats: int) -> float:
    import torch
    from encode_speed import scans

    from lidarplace.models.encoder import get_encoder
    from lidarplace.service.threads import one_torch_thread_by_default, own_torch_threads

    cloud = scans()[0]
    if case == CASES[2]:
        one_torch_thread_by_default()
    else:
        torch.set_num_threads(threads)
    encoder = get_encoder("bspr")
    encoder.describe(cloud)
    times = []

    def encode() -> None:
        if case == CASES[2]:
            own_torch_threads(threads)
        for index in range(repeats + 2):
            started = time.perf_counter()
            encoder.describe(cloud)
            if index >= 2:
                times.append(1e3 * (time.perf_counter() - started))

    if case == CASES[0]:
        encode()
    else:
        worker = threading.Thread(target=encode)
        worker.start()
        worker.join()
    return float(np.median(times))


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--rounds", type=int, default=3, help="each case once a round, in turn")
    parser.add_argument("--case", choices=CASES, help=argparse.SUPPRESS)  # one case, in this process
    args = parser.parse_args()
    if args.case:
        print(run_case(args.case, args.threads, args.repeats))
        return
    medians = {case: [] for case in CASES}
    for _ in range(args.rounds):
        for case in CASES:
            environment = {**os.environ, **(OPENMP_DEFAULTS if case == CASES[2] else {})}
            done = subprocess.run([sys.executable, __file__, "--case", case, "--threads", str(args.threads),
                                   "--repeats", str(args.repeats)], capture_output=True, text=True, check=True,
                                  env=environment)
            medians[case].append(float(done.stdout.split()[-1]))
    print(f"bspr describe, KITTI 00 scan 000094, {args.threads} torch threads, median of {args.repeats} a round")
    for case, values in medians.items():
        print(f"{case:<32} " + "  ".join(f"{value:6.1f}" for value in values) + " ms, "
              f"{np.median(values) / np.median(medians[CASES[0]]):.2f} x main")


if __name__ == "__main__":
    main()
