"""Encoding a sequence's scans on a Ray cluster: one encoder per worker, batches back in order to one writer.

`RayEncoding(encoder, sequence_path, address)` starts `workers` Ray actors (one CPU and one torch thread
each); each holds a copy of the encoder, made once, opens the sequence itself and reads the frames it is
given, so only frame numbers go out and descriptions come back. `describe(batches)` yields each batch's
descriptions in the order the batches were given, with at most two batches a worker in flight. A worker that
dies is restarted and its batch sent again (`MAX_RETRIES`); the caller writes what comes back, so a batch is
stored once whichever worker encoded it.

`address`: "local" starts a cluster in this process with `workers` CPUs (and stops it on `close`); "auto" or
"HOST:PORT" joins a running one (`ray start --head` on the head node) from one of its nodes, "ray://HOST:10001"
from outside it (Ray Client); every node must read the sequence at the same path.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Iterable, Iterator
from pathlib import Path

from lidarplace.index.errors import DatabaseError
from lidarplace.models.encoder import Description, Encoder

MAX_RETRIES = 3


class ClusterError(DatabaseError):
    pass


class _Worker:
    def __init__(self, encoder: Encoder, sequence_path: str):
        import torch

        from lidarplace.models.allocator import keep_freed_memory
        from lidarplace.scans.sequence import open_sequence

        torch.set_num_threads(1)
        keep_freed_memory()  # this Ray worker's process-wide settings, at its entry
        self.encoder, self.sequence = encoder, open_sequence(sequence_path)

    def describe(self, frames: list[int]) -> list[Description]:
        return self.encoder.describe_batch([self.sequence.read(frame).points for frame in frames])


class RayEncoding:
    def __init__(self, encoder: Encoder, sequence_path: str | Path, address: str = "local",
                 workers: int | None = None):
        try:
            import ray
        except ImportError:
            raise ClusterError("Ray is not installed: pip install 'ray[default]' (or leave out --ray)") from None
        self._ray = ray
        self._started = False
        if not ray.is_initialized():
            if address == "local":
                ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, logging_level="ERROR",
                         configure_logging=False)
                self._started = True
            else:
                try:
                    ray.init(address=address, logging_level="ERROR", configure_logging=False)
                except (ConnectionError, ValueError, RuntimeError) as error:
                    raise ClusterError(f"cannot join the Ray cluster at {address!r}: {error}; expected 'local', "
                                       "'auto' or the HOST:PORT of a running head (ray start --head)") from None
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        # a batch is sent again for as long as its worker can be restarted: a worker on a node that died is
        # unreachable until the cluster notices, and bounded task retries would be spent meanwhile
        worker = ray.remote(num_cpus=1, max_restarts=MAX_RETRIES, max_task_retries=-1)(_Worker)
        self._encoder = ray.put(encoder)  # held for as long as the workers: a restarted one is made from it
        self._workers = [worker.remote(self._encoder, str(Path(sequence_path).resolve())) for _ in range(count)]

    def describe(self, batches: Iterable[list[int]]) -> Iterator[list[Description]]:
        pending = deque()
        for number, frames in enumerate(batches):
            pending.append(self._workers[number % len(self._workers)].describe.remote(list(frames)))
            if len(pending) >= 2 * len(self._workers):
                yield self._result(pending.popleft())
        while pending:
            yield self._result(pending.popleft())

    def _result(self, reference) -> list[Description]:
        try:
            return self._ray.get(reference)
        except self._ray.exceptions.RayTaskError as error:  # the encoder refused a scan: its own error
            raise error.as_instanceof_cause() from None
        except self._ray.exceptions.RayActorError as error:
            raise ClusterError(f"a Ray worker died {MAX_RETRIES + 1} times on one batch: {error}") from None

    def close(self) -> None:
        for worker in self._workers:
            self._ray.kill(worker)
        self._workers = []
        if self._started:
            self._ray.shutdown()

    def __enter__(self) -> RayEncoding:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
