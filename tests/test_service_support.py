"""Small scans and sequences for the service tests, and a real uvicorn server on a free port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from lidarplace.scans.sequence import write_sequence


def street_scan(seed: int, points: int = 4000) -> np.ndarray:
    """A cloud with structure that differs by seed: walls and posts around the origin, x forward, z up."""
    rng = np.random.default_rng(seed)
    angles = rng.uniform(-np.pi, np.pi, points)
    ranges = rng.uniform(3.0, 40.0, size=8)[(np.floor((angles + np.pi) / (2 * np.pi) * 8).astype(int)) % 8]
    heights = rng.uniform(0.0, rng.uniform(1.0, 8.0), points)
    xyz = np.column_stack([ranges * np.cos(angles), ranges * np.sin(angles), heights - 1.7])
    intensity = rng.uniform(0, 1, points)
    return np.column_stack([xyz, intensity]).astype(np.float32)


def write_street(folder: Path, frames: int, points: int = 4000, seed: int = 0, period: float = 0.1) -> Path:
    scans = [street_scan(seed * 1000 + f, points) for f in range(frames)]
    poses = np.repeat(np.eye(4)[None], frames, axis=0)
    poses[:, 0, 3] = np.arange(frames) * 2.0
    write_sequence(folder, scans, poses, np.arange(frames) * period)
    return folder


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Server:
    """`lidarplace serve` on 127.0.0.1 in a child process, with settings from the environment."""

    def __init__(self, data: Path, **settings: str):
        self.data = data
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "LIDARPLACE_DATA": str(data), "LIDARPLACE_DEMO": "false",
                    **{f"LIDARPLACE_{key.upper()}": value for key, value in settings.items()}}
        self.process: subprocess.Popen | None = None
        self.log = data.parent / f"server-{self.port}.log"  # a file, not a pipe: nobody reads it while it runs

    def log_tail(self, characters: int = 4000) -> str:
        return self.log.read_text(errors="replace")[-characters:] if self.log.is_file() else ""

    def start(self, timeout: float = 90.0) -> Server:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with self.log.open("ab") as log:
            self.process = subprocess.Popen(
                [str(Path(sys.executable).with_name("lidarplace")), "serve", "--host", "127.0.0.1", "--port",
                 str(self.port)],
                env=self.env, stdout=subprocess.DEVNULL, stderr=log)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited: {self.log_tail(2000)}")
            try:
                if httpx.get(f"{self.url}/health", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"the server did not answer /health within {timeout} s")

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=30)

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> Server:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
