"""Query scans of concurrent requests encoded together on one thread (`lidarplace.service.batching`)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from test_service_support import street_scan

from lidarplace.models.encoder import EncoderError, get_encoder
from lidarplace.service.batching import Busy, EncodeBatcher
from lidarplace.service.errors import _respond


class SlowEncoder:
    """A ScanContext whose batches take a while, so that the queue fills while one runs."""

    def __init__(self, seconds: float):
        self.inner, self.seconds, self.name = get_encoder("scancontext"), seconds, "slow"
        self.threads: set[int] = set()

    def describe(self, points):
        return self.describe_batch([points])[0]

    def describe_batch(self, clouds):
        self.threads.add(threading.get_ident())
        time.sleep(self.seconds)
        return self.inner.describe_batch(clouds)


def describe_at_once(batcher, clouds):
    results, errors = [None] * len(clouds), [None] * len(clouds)

    def one(index):
        try:
            results[index] = batcher.describe(clouds[index])
        except Exception as error:
            errors[index] = error

    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(clouds))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return results, errors


def test_concurrent_scans_share_batches_on_one_thread_and_get_their_own_descriptions():
    encoder = SlowEncoder(0.05)
    batcher = EncodeBatcher(encoder, max_batch=8, max_queued=64)
    clouds = [street_scan(seed, 2000)[:, :3] for seed in range(12)]
    try:
        results, errors = describe_at_once(batcher, clouds)
    finally:
        batcher.close()
    assert errors == [None] * 12
    for cloud, result in zip(clouds, results, strict=True):
        alone = encoder.inner.describe(cloud)
        assert np.allclose(result.vector, alone.vector) and np.allclose(result.payload, alone.payload)
    assert sum(batcher.batches) == 12 and max(batcher.batches) > 1 and max(batcher.batches) <= 8
    assert len(encoder.threads) == 1


def test_a_bad_scan_fails_alone():
    batcher = EncodeBatcher(SlowEncoder(0.05), max_batch=8, max_queued=64)
    clouds = [street_scan(1, 2000)[:, :3], np.zeros((0, 3), np.float32), street_scan(2, 2000)[:, :3]]
    try:
        results, errors = describe_at_once(batcher, clouds * 2)
    finally:
        batcher.close()
    assert [error is None for error in errors] == [True, False, True] * 2
    assert all(isinstance(error, EncoderError) for error in errors if error is not None)
    assert all(result is not None for result, error in zip(results, errors, strict=True) if error is None)


def test_past_the_queue_bound_a_query_is_refused_with_retry_after():
    batcher = EncodeBatcher(SlowEncoder(1.0), max_batch=1, max_queued=2)
    try:
        results, errors = describe_at_once(batcher, [street_scan(seed, 2000)[:, :3] for seed in range(6)])
    finally:
        batcher.close()
    refused = [error for error in errors if error is not None]
    assert refused and all(isinstance(error, Busy) for error in refused)
    assert Busy.status == 503 and "encode_max_queued" in refused[0].detail
    assert _respond(refused[0]).headers["retry-after"] == str(Busy.retry_after_s)
    assert sum(result is not None for result in results) == 6 - len(refused) >= 3
    with pytest.raises(Busy, match="shutting down"):
        batcher.describe(street_scan(0, 2000)[:, :3])


def test_each_batch_runs_on_the_torch_threads_asked_for_just_before_it():
    import torch

    class ThreadCountingEncoder(SlowEncoder):
        def describe_batch(self, clouds):
            self.counts.append(torch.get_num_threads())
            return super().describe_batch(clouds)

    encoder = ThreadCountingEncoder(0.0)
    encoder.counts = []
    wanted = [2]
    batcher = EncodeBatcher(encoder, max_batch=8, max_queued=64, threads=lambda: wanted[0])
    cloud = street_scan(3, 2000)[:, :3]
    try:
        batcher.describe(cloud)
        wanted[0] = 1  # as when a job process starts encoding on this machine
        batcher.describe(cloud)
        wanted[0] = 2
        batcher.describe(cloud)
    finally:
        batcher.close()
    assert encoder.counts == [2, 1, 2]


def test_queries_encode_on_one_thread_while_a_job_encodes_here(tmp_path):
    from lidarplace.service.databases import Databases
    from lidarplace.service.jobs.manager import JobManager
    from lidarplace.service.settings import Settings

    settings = Settings(data=tmp_path, encode_threads=2)
    jobs = JobManager(settings)
    databases = Databases(settings, jobs.encoding_here)
    assert databases._encode_threads() == 2
    jobs._processes["job"] = object()  # a worker process running
    assert databases._encode_threads() == 1
    remote = JobManager(Settings(data=tmp_path, ray_address="ray-head:10001"))
    remote._processes["job"] = object()  # its worker encodes on the cluster
    assert Databases(settings, remote.encoding_here)._encode_threads() == 2
