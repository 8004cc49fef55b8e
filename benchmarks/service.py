"""Query latency and throughput of the HTTP service, beside the same steps in-process, for the default
encoder (bspr) and ScanContext, with 1, 4 and 16 clients, with and without a build job running.

Starts uvicorn on 127.0.0.1 (a free port) with its default settings over a temporary data directory holding:
- `bspr`: the demo's session 00 (10 simulated HDL-64 scans, `lidarplace.service.demo`) built with the default
  encoder, no place scans and no pose model, queried with the demo's session-01 scans (about 120k points);
- `scancontext-N`: N ScanContext places (default 10k and 100k), queried with the 121,618-point KITTI 00 scan
  000094;
- `demo`: the demo database as `make serve` builds it (place scans and pose model), queried as the README
  does (the default verify_top: up to 3 registrations, stopping at the first that verifies, and the map-free
  pose).
For each database and number of clients (and one client sending a query every 0.1 s, `1@10Hz`, as a sensor
would, where the others send each query as soon as the last is answered) it prints p50, p95 and p99 latency,
queries a second, the 5xx answers and connection errors, the p50 of the route's own `timings_ms.total` (decode
to search or pose: the rest of a query's latency is HTTP, the body's transfer and the answer's JSON), the
in-process p50 of what the route runs (decode, encode on one thread, search; for `demo` that is left out) and
HTTP over in-process; then, per database, the throughput at 16 clients over the best of 1-16 and p99 over p50
at 16. The one-client row and the in-process figure come from three blocks of each, taken in turn, since the
machine's speed drifts from one minute to the next by as much as the ratio is meant to show. `--build` repeats
every level while build jobs encode a 4000-point street sequence with bspr into another database (one after the
other, in the service's job worker); its rows are divided by the idle in-process figure.

    .venv/bin/python benchmarks/service.py [--sizes 10000 100000] [--requests 64] [--build]

Places of `scancontext-N` are the fixture scans' ScanContext matrices with their columns rolled (yaw) and noise
added, so the re-ranking sees realistic payloads; their ring keys are recomputed from the perturbed matrices, as
the encoder defines them. Numbers on a shared machine are noisy: compare the ratios, on an idle machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from contextlib import nullcontext
from pathlib import Path

import faiss
import httpx
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from test_service_support import Server, write_street  # noqa: E402

from lidarplace.index import Place, PlaceDatabase  # noqa: E402
from lidarplace.index.build import build_database  # noqa: E402
from lidarplace.localisation.locate import Localiser, database_encoder  # noqa: E402
from lidarplace.models.allocator import keep_freed_memory  # noqa: E402
from lidarplace.models.encoder import DEFAULT_ENCODER, get_encoder, l2_normalise  # noqa: E402
from lidarplace.service import demo  # noqa: E402
from lidarplace.service.auth import hash_key  # noqa: E402
from lidarplace.service.scans import decode_body  # noqa: E402
from lidarplace.service.settings import Settings  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "real"
KITTI_QUERY = DATA / "kitti00" / "000094.bin"
BASES = sorted((DATA / "kitti00").glob("*.bin")) + sorted((DATA / "kitti08_pair").glob("*.bin"))
BATCH = 5000
KEY = "bench"
ROUNDS = 3  # blocks of one client, each after an in-process block
# queries each of several clients sends at least: with 4 each, the block's start and end, when fewer clients are
# busy, took 16 bspr clients to 0.71 of the best throughput, against 0.98-1.00 with 20 each (2026-12-24 06:50-07:05)
PER_CLIENT = 20
# one client sending a query every 1 / PACED_HZ seconds, as a 10 Hz sensor would: with the service's old short
# OpenMP spin one bspr client took 43.0 ms in this row against 32.9 back to back (2026-12-24 07:32)
PACED_HZ = 10
PACED = f"1@{PACED_HZ}Hz"


def fill_scancontext(path: Path, count: int, rng: np.random.Generator) -> None:
    encoder = get_encoder("scancontext")
    contexts = np.stack([encoder.describe(np.fromfile(p, dtype=np.float32).reshape(-1, 4)).payload for p in BASES])
    with PlaceDatabase.create(path, encoder) as database:
        for start in range(0, count, BATCH):
            n = min(BATCH, count - start)
            base = contexts[rng.integers(len(contexts), size=n)]
            rolled = np.take_along_axis(base, (np.arange(60)[None, None, :] + rng.integers(60, size=(n, 1, 1))) % 60,
                                        axis=2)
            payloads = np.maximum(rolled + rng.normal(0, 0.3, rolled.shape) * (rolled > 0), 0).astype(np.float32)
            vectors = l2_normalise(payloads.mean(axis=2))
            poses = np.repeat(np.eye(4)[None], n, axis=0)
            poses[:, :2, 3] = rng.uniform(-2000, 2000, (n, 2))
            database.add([Place(session=f"s{(start + i) // 1000}", frame=start + i, vector=vectors[i],
                                payload=payloads[i], timestamp=float(start + i), pose=poses[i]) for i in range(n)])


def percentiles(latencies: list[float]) -> tuple[float, float, float]:
    p50, p95, p99 = np.percentile(np.asarray(latencies) * 1e3, [50, 95, 99])
    return float(p50), float(p95), float(p99)


def in_process(path: Path, bodies: list[bytes], requests: int) -> list[float]:
    """Seconds of each of `requests` runs of the route's steps on this thread (warm), with the service's thread
    settings."""
    settings = Settings()
    faiss.omp_set_num_threads(settings.search_threads)
    torch.set_num_threads(settings.encode_threads)
    database = PlaceDatabase.open(path)
    localiser = Localiser(database, database_encoder(database))
    latencies = []
    for index in range(requests + 3):
        started = time.perf_counter()
        scan = decode_body(bodies[index % len(bodies)], None, settings.max_points, "query")
        localiser.locate(scan.points, top_n=5, verify_top=0)
        latencies.append(time.perf_counter() - started)
    database.close()
    return latencies[3:]


def over_http(url: str, name: str, bodies: list[bytes], clients: int, requests: int, params: dict,
              period: float = 0.0) -> dict:
    """Latencies and the route's own times (seconds) of `requests` queries from `clients` threads, each sending
    a query every `period` seconds at most (0: each as soon as the last is answered), the 5xx answers,
    connection errors and the seconds the block took."""
    latencies, routes, server_errors, broken, lock = [], [], [0], [0], threading.Lock()

    def run(count: int, offset: int) -> None:
        with httpx.Client(base_url=url, timeout=120) as client:
            started = time.perf_counter()
            for index in range(count):
                if index and period:
                    time.sleep(max(0.0, started + period - time.perf_counter()))
                started = time.perf_counter()
                try:
                    body = bodies[(offset + index) % len(bodies)]
                    response = client.post(f"/v1/databases/{name}/query", content=body, params=params,
                                           headers={"content-type": "application/x-kitti-bin"})
                except httpx.HTTPError:
                    with lock:
                        broken[0] += 1
                    continue
                elapsed = time.perf_counter() - started
                with lock:
                    if response.status_code >= 500:
                        server_errors[0] += 1
                    else:
                        answer = response.json()
                        assert response.status_code == 200 and len(answer["matches"]) == 5, response.text
                        latencies.append(elapsed)
                        routes.append(answer["timings_ms"]["total"] / 1e3)

    run(2, 0)  # warm the server's handle and encoder
    latencies.clear()
    routes.clear()
    threads = [threading.Thread(target=run, args=(max(1, requests // clients), n)) for n in range(clients)]
    started = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return {"latencies": latencies, "routes": routes, "5xx": server_errors[0], "broken": broken[0],
            "seconds": time.perf_counter() - started}


def one_client(url: str, name: str, path: Path, bodies: list[bytes], requests: int, params: dict
               ) -> tuple[dict, list[float]]:
    """One client over HTTP in ROUNDS blocks, each right after a block of the same steps in-process (`path`
    None: none), so that the machine's speed, which drifts between minutes here, moves both alike: the pooled
    HTTP block and the pooled in-process latencies."""
    blocks, local = [], []
    for _ in range(ROUNDS):
        if path is not None:
            local += in_process(path, bodies, max(1, requests // ROUNDS))
        blocks.append(over_http(url, name, bodies, 1, max(1, requests // ROUNDS), params))
    pooled = {key: sum((block[key] for block in blocks), [] if key in ("latencies", "routes") else 0)
              for key in blocks[0]}
    return pooled, local


def summary(block: dict) -> dict:
    p50, p95, p99 = percentiles(block["latencies"])
    return {"p50": p50, "p95": p95, "p99": p99, "throughput": len(block["latencies"]) / block["seconds"],
            "5xx": block["5xx"], "broken": block["broken"], "route": percentiles(block["routes"])[0]}


class Builds:
    """Build jobs one after another, each into a new database, while the block runs."""

    def __init__(self, url: str):
        self.url, self.stop, self.started = url, threading.Event(), 0
        self.thread = threading.Thread(target=self._run)

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, headers={"x-api-key": KEY}, timeout=120) as client:
            while not self.stop.is_set():
                self.started += 1
                job = client.post("/v1/jobs", json={"kind": "build", "params": {
                    "sequence": "load", "database": f"load-{self.started}", "batch_size": 8}}).json()
                while not self.stop.is_set() and client.get(f"/v1/jobs/{job['id']}").json()["state"] in (
                        "queued", "running"):
                    time.sleep(0.5)
                client.delete(f"/v1/jobs/{job['id']}")  # 409 where it ended already

    def __enter__(self) -> Builds:
        self.thread.start()
        time.sleep(3)  # the worker has started encoding
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()


def main() -> None:
    keep_freed_memory()  # process-wide, so set at the entry (models/allocator.py)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--requests", type=int, default=64, help="Queries per database and number of clients "
                        f"(at least {PER_CLIENT} a client).")
    parser.add_argument("--build", action="store_true", help="Also measure while build jobs run.")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"cpus {os.cpu_count()}; service settings: defaults")
    with tempfile.TemporaryDirectory(prefix="lidarplace-bench-") as folder:
        data = Path(folder) / "var"
        sequences = data / "sequences"
        demo.create_demo(Settings(data=data))  # as `make serve` makes it on first start
        build_database(sequences / "demo/00", data / "databases/bspr", get_encoder(DEFAULT_ENCODER), session="00")
        demo_scans = [p.read_bytes() for p in sorted((sequences / "demo/01/velodyne").glob("*.bin"))]
        databases = {"bspr": demo_scans}
        for size in args.sizes:
            started = time.perf_counter()
            fill_scancontext(data / "databases" / f"scancontext-{size}", size, rng)
            print(f"filled scancontext-{size}: {size} places in {time.perf_counter() - started:.1f} s")
            databases[f"scancontext-{size}"] = [KITTI_QUERY.read_bytes()]
        if args.build:
            write_street(sequences / "load", 2000, points=4000)
        points = {name: len(bodies[0]) // 16 for name, bodies in databases.items()}
        with Server(data, demo="true", api_key_hashes=f'["{hash_key(KEY)}"]') as server:
            print(f"\n{'database':<20} {'points':>7} {'clients':>7} {'build':>5} {'p50 ms':>8} {'p95 ms':>8} "
                  f"{'p99 ms':>8} {'q/s':>6} {'5xx':>4} {'conn':>4} {'route p50':>9} {'in-proc p50':>11} "
                  f"{'HTTP/in-proc':>12}")
            for name, bodies in {**databases, "demo": demo_scans}.items():
                params, reference = {"verify_top": 0} if name != "demo" else {}, None
                for building in (False, True) if args.build else (False,):
                    # beside a build, this process lacks the service's OpenMP settings (one bspr query took 282 ms
                    # here against 133 ms over HTTP, 06:31), so rows with builds keep the idle reference
                    rows, path = {}, None if name == "demo" or building else data / "databases" / name
                    with Builds(server.url) if building else nullcontext():
                        block, local = one_client(server.url, name, path, bodies, args.requests, params)
                        reference = percentiles(local)[0] if local else reference
                        for clients in (1, PACED, 4, 16):
                            if clients == 1:
                                row = summary(block)
                            elif clients == PACED:
                                row = summary(over_http(server.url, name, bodies, 1, args.requests // 2, params,
                                                        period=1 / PACED_HZ))
                            else:
                                row = summary(over_http(server.url, name, bodies, clients,
                                                        max(args.requests, PER_CLIENT * clients), params))
                            rows[clients] = row
                            ratio = f"{row['p50'] / reference:>12.2f}" if reference else f"{'-':>12}"
                            print(f"{name:<20} {points.get(name, len(bodies[0]) // 16):>7} {clients:>7} "
                                  f"{'yes' if building else 'no':>5} {row['p50']:>8.1f} {row['p95']:>8.1f} "
                                  f"{row['p99']:>8.1f} {row['throughput']:>6.1f} {row['5xx']:>4} {row['broken']:>4} "
                                  f"{row['route']:>9.1f} {reference or float('nan'):>11.1f} {ratio}")
                    best = max(rows[clients]["throughput"] for clients in (1, 4, 16))
                    print(f"{'':<20} 16 clients: throughput {rows[16]['throughput'] / best:.2f} of the best, "
                          f"p99 {rows[16]['p99'] / rows[16]['p50']:.2f} x p50")


if __name__ == "__main__":
    main()
