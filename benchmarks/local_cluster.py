"""The one-machine deployment of docker/local-cluster.sh measured: builds on 1 and 2 Ray nodes, queries on 1 and
2 replicas over the shared Milvus server against one replica over FAISS, each replica's memory (docs/scale.md).

A simulated session (`--frames` VLP-16 frames of the urban world) is built by build jobs through replica A
(ScanContext, batches of `--batch-size`, FAISS databases): with the cluster's two nodes, then with the second
node stopped;
scans a second from the job's start to its end (the workers' start-up included). Then `--clients` client threads
send the session's scans as queries (top 5) for `--seconds` each: to replica A over a Milvus database, to A and B
in turn over the same database, and to A over a FAISS database of the same places; answers a second and the
median latency. Last, each replica's resident memory now and at its peak (VmRSS, VmHWM).

    .venv/bin/python benchmarks/local_cluster.py [--frames 200] [--clients 16] [--seconds 20] [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from lidarplace.clients.local_cluster import LocalCluster
from lidarplace.scans.sequence import open_sequence

BIN = Path(sys.executable).parent


def build(client: httpx.Client, deployment: LocalCluster, name: str, index: str, sequence: Path,
          batch_size: int) -> float:
    """Scans a second of a build job through replica A into a new database `name`."""
    created = client.post(f"{deployment.a}/v1/databases", headers=deployment.key,
                          json={"name": name, "encoder": "scancontext", "index": index, "place_scans": False})
    created.raise_for_status()
    job = client.post(f"{deployment.a}/v1/jobs", headers=deployment.key, json={
        "kind": "build", "params": {"sequence": str(sequence), "database": name, "batch_size": batch_size,
                                    "place_scans": False}})
    if job.is_error:
        raise SystemExit(f"build job refused: {job.status_code} {job.text}")
    job = job.json()
    deadline = time.monotonic() + 600
    while job["state"] in ("queued", "running"):
        if time.monotonic() > deadline:
            raise SystemExit(f"build job {job['id']} still {job['state']} after 600 s")
        time.sleep(0.2)
        job = client.get(f"{deployment.a}/v1/jobs/{job['id']}").json()
    if job["state"] != "succeeded":
        raise SystemExit(f"build job {job['id']} {job['state']}: {job['error']}")
    return job["result"]["added"] / (job["finished"] - job["started"])


def load(urls: list[str], database: str, bodies: list[bytes], clients: int, seconds: float) -> tuple[float, float]:
    """Answers a second and median milliseconds of `clients` threads querying `urls` in turn for `seconds`."""
    latencies, failures, stop = [], [], time.monotonic() + seconds

    def client_thread(number: int) -> None:
        with httpx.Client(timeout=60) as client:
            turn = number
            while time.monotonic() < stop:
                url, body = urls[turn % len(urls)], bodies[turn % len(bodies)]
                start = time.monotonic()
                answer = client.post(f"{url}/v1/databases/{database}/query", content=body,
                                     params={"top_n": 5, "format": "kitti"})
                if answer.status_code != 200:
                    failures.append(f"{answer.status_code} {answer.text[:200]}")
                latencies.append(time.monotonic() - start)
                turn += 1

    threads = [threading.Thread(target=client_thread, args=(number,)) for number in range(clients)]
    began = time.monotonic()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if failures:
        raise SystemExit(f"{len(failures)} queries failed, the first: {failures[0]}")
    return len(latencies) / (time.monotonic() - began), 1e3 * statistics.median(latencies)


def memory_mb(deployment: LocalCluster, replica: str) -> tuple[float, float]:
    status = Path(f"/proc/{deployment.pid(replica)}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines())
    return tuple(int(fields[name].split()[0]) / 1024 for name in ("VmRSS", "VmHWM"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=20)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--work", type=Path, default=Path("var/benchmarks/local-cluster"))
    args = parser.parse_args()
    args.work = args.work.resolve()  # the replicas take the job's sequence path as given
    shutil.rmtree(args.work, ignore_errors=True)
    sequences = args.work / "sequences" / "bench"
    subprocess.run([str(BIN / "lidarplace"), "simulate", "--world", "urban", "--seed", "7", "--sessions", "1",
                    "--frames", str(args.frames), "--sensor", "vlp16", "--out", str(sequences)], check=True,
                   capture_output=True, timeout=600)
    scans = open_sequence(sequences / "00")
    bodies = [np.ascontiguousarray(scans.read(frame).points, np.float32).tobytes()
              for frame in range(0, args.frames, max(1, args.frames // 50))]
    deployment = LocalCluster(args.work)
    client = httpx.Client(timeout=60)
    try:
        deployment.script("start")
        builds = {"2 nodes": build(client, deployment, "embedded", "faiss", sequences / "00", args.batch_size)}
        build(client, deployment, "shared", "milvus", sequences / "00", args.batch_size)
        deployment.script("stop-node")
        builds["1 node"] = build(client, deployment, "one-node", "faiss", sequences / "00", args.batch_size)
        queries = {
            "1 replica, Milvus": load([deployment.a], "shared", bodies, args.clients, args.seconds),
            "2 replicas, Milvus": load([deployment.a, deployment.b], "shared", bodies, args.clients, args.seconds),
            "1 replica, FAISS": load([deployment.a], "embedded", bodies, args.clients, args.seconds),
        }
        memory = {replica: memory_mb(deployment, replica) for replica in ("replica-a", "replica-b")}
    finally:
        deployment.script("stop")
    print(f"| build ({args.frames} frames, ScanContext, batches of {args.batch_size}) | scans/s |\n|---|---|")
    for where, rate in builds.items():
        print(f"| Ray cluster, {where} | {rate:.1f} |")
    print(f"\n| queries ({args.clients} clients, {args.seconds:g} s) | answers/s | median ms |\n|---|---|---|")
    for where, (rate, median) in queries.items():
        print(f"| {where} | {rate:.1f} | {median:.0f} |")
    print("\n| replica | RSS MB | peak RSS MB |\n|---|---|---|")
    for replica, (rss, peak) in memory.items():
        print(f"| {replica} | {rss:.0f} | {peak:.0f} |")


if __name__ == "__main__":
    main()
