"""A handle on the one-machine deployment of `docker/local-cluster.sh` (docs/scale.md): free loopback ports for
its parts, the replicas' URLs and API key, its commands, its logs and a part's process group. The tests and
`benchmarks/local_cluster.py` drive it; the script is the checkout's, beside this package's source."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "docker" / "local-cluster.sh"


def free_port(pair: bool = False) -> int:
    """A port free on 127.0.0.1 (with `pair`, the next one too: Ray's client server takes it)."""
    while True:
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        if not pair:
            return port
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port + 1))
                return port
            except OSError:
                continue


class LocalClusterError(RuntimeError):
    """A command of the deployment's script failed; the message carries its errors and the parts' logs."""


class LocalCluster:
    """The deployment in `folder`, on ports picked free now (Ray's, Milvus's and the two replicas')."""

    def __init__(self, folder: Path):
        if not SCRIPT.is_file():
            raise FileNotFoundError(f"{SCRIPT}: no deployment script; expected a checkout of lidarplace")
        self.folder = Path(folder)
        self.env = {**os.environ, "VENV": str(Path(sys.executable).parent.parent),
                    "RAY_PORT": str(free_port(pair=True)), "MILVUS_PORT": str(free_port()),
                    "PORT_A": str(free_port()), "PORT_B": str(free_port())}
        self.a = f"http://127.0.0.1:{self.env['PORT_A']}"
        self.b = f"http://127.0.0.1:{self.env['PORT_B']}"

    def script(self, command: str, timeout: float = 240) -> None:
        """`local-cluster.sh COMMAND FOLDER` (start, stop, stop-node, start-node, start-milvus)."""
        done = subprocess.run([str(SCRIPT), command, str(self.folder)], env=self.env, capture_output=True,
                              text=True, timeout=timeout)
        if done.returncode != 0:
            raise LocalClusterError(f"local-cluster.sh {command}: {done.stderr[-3000:]}\n{self.logs()}")

    def logs(self) -> str:
        return "\n".join(f"--- {log.name}\n{log.read_text(errors='replace')[-1500:]}"
                         for log in sorted((self.folder / "logs").glob("*.log")))

    def pid(self, name: str) -> int:
        """The process group of part `name` (ray-head, ray-node, milvus, replica-a, replica-b)."""
        return int((self.folder / "pids" / name).read_text())

    def kill(self, name: str) -> None:
        """SIGKILL to the whole process group of part `name`."""
        os.killpg(self.pid(name), signal.SIGKILL)

    @property
    def key(self) -> dict:
        return {"X-API-Key": (self.folder / "api_key").read_text().strip()}
