"""Encoding the scans of concurrent queries together, on one thread per encoder.

Every query's scan goes to its encoder's queue; one thread takes whatever is queued (up to `max_batch`, after
waiting up to `wait_s` for more once the first arrived) through one `describe_batch`. A lone query waits for
nobody; under load the batches grow by themselves while the previous one computes. Running every forward pass
on the same thread also keeps torch's and OpenMP's thread pools to one: each request thread that ran a model
built and fought its own (`lidarplace.service.threads`: only this thread runs torch on more than one thread).
Past `max_queued` waiting scans, a query is refused with 503 and `Retry-After` instead of waiting ever longer.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from lidarplace.models.encoder import Description, Encoder
from lidarplace.service.errors import ApiError
from lidarplace.service.threads import own_torch_threads


class Busy(ApiError):
    status, kind = 503, "busy"
    retry_after_s = 1


@dataclass
class _Pending:
    points: np.ndarray
    done: threading.Event = field(default_factory=threading.Event)
    description: Description | None = None
    error: BaseException | None = None


class EncodeBatcher:
    def __init__(self, encoder: Encoder, max_batch: int, max_queued: int, wait_s: float = 0.0,
                 threads: Callable[[], int] = lambda: 1):
        """`threads`: the torch threads of the next batch, asked before each."""
        self.encoder, self.max_batch, self.max_queued, self.wait_s = encoder, max_batch, max_queued, wait_s
        self.threads = threads
        self.batches: deque[int] = deque(maxlen=1000)  # the sizes of the last batches run, for tests
        self._queue: deque[_Pending] = deque()
        self._condition = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"encode-{encoder.name}", daemon=True)
        self._thread.start()

    def describe(self, points: np.ndarray) -> Description:
        """The scan's description, computed with the others queued meanwhile; blocks until it is done."""
        pending = _Pending(points)
        with self._condition:
            if self._closed:
                raise Busy("the service is shutting down; send the query again to another replica or later")
            if len(self._queue) >= self.max_queued:
                raise Busy(f"{len(self._queue)} scans wait for the {self.encoder.name} encoder already (setting "
                           f"encode_max_queued); send the query again in a second")
            self._queue.append(pending)
            self._condition.notify()
        pending.done.wait()
        if pending.error is not None:
            raise pending.error
        return pending.description

    def close(self) -> None:
        with self._condition:
            self._closed = True
            self._condition.notify()
        self._thread.join(timeout=60)

    def _next_batch(self) -> list[_Pending] | None:
        with self._condition:
            while not self._queue and not self._closed:
                self._condition.wait()
            if not self._queue:
                return None
            deadline = time.monotonic() + self.wait_s
            while len(self._queue) < self.max_batch and (left := deadline - time.monotonic()) > 0:
                self._condition.wait(left)
            return [self._queue.popleft() for _ in range(min(self.max_batch, len(self._queue)))]

    def _run(self) -> None:
        threads = None
        while (batch := self._next_batch()) is not None:
            if (wanted := self.threads()) != threads:
                own_torch_threads(threads := wanted)
            try:
                described = self.encoder.describe_batch([pending.points for pending in batch])
            except Exception:  # one bad scan must not fail the others: each alone, with its own error
                described = None
            for index, pending in enumerate(batch):
                if described is not None:
                    pending.description = described[index]
                else:
                    try:
                        pending.description = self.encoder.describe(pending.points)
                    except Exception as error:
                        pending.error = error
                pending.done.set()
            self.batches.append(len(batch))
