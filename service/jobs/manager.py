"""Starting queued jobs in worker processes, at most `job_workers` at once and one writer per database;
reaping them; cancelling them. Runs as a thread of the service."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from functools import cached_property
from pathlib import Path

from pydantic import ValidationError

from lidarplace.service.errors import Conflict, NotFound, Unprocessable
from lidarplace.service.jobs.kinds import KINDS
from lidarplace.service.jobs.paths import WORKER_LOG, confined
from lidarplace.service.jobs.store import FINAL, JOBS_DB, JobStore
from lidarplace.service.settings import Settings
from lidarplace.service.threads import child_environment

POLL_SECONDS = 0.1


class JobManager:
    def __init__(self, settings: Settings):
        self.settings = settings
        self._processes: dict[str, subprocess.Popen] = {}
        self._mutex = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @cached_property
    def store(self) -> JobStore:
        """Opened on first use, so that creating the app writes nothing to the data directory."""
        return JobStore(self.settings.data / JOBS_DB)

    # ---- lifecycle -------------------------------------------------------------------------------------

    def start(self) -> None:
        self.store.interrupt_running()
        self._thread = threading.Thread(target=self._loop, name="lidarplace-jobs", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop starting jobs; the workers still running end with the service and read as interrupted."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with self._mutex:
            processes, self._processes = dict(self._processes), {}
        for job_id, process in processes.items():
            self.store.finish(job_id, "interrupted", error="the service stopped while this job ran; submit it "
                                                           "again (a build continues where it stopped)")
            process.terminate()
            process.wait()

    def encoding_here(self) -> bool:
        """Whether a job runs in a worker process on this machine and encodes here (not on a remote Ray
        cluster), so that it takes CPUs."""
        return bool(self._processes) and self.settings.ray_address in (None, "local")

    def _loop(self) -> None:
        while not self._stop.wait(POLL_SECONDS):
            self._reap()
            self._launch()

    def _reap(self) -> None:
        with self._mutex:
            ended = {job_id: p for job_id, p in self._processes.items() if p.poll() is not None}
            for job_id in ended:
                del self._processes[job_id]
        for job_id, process in ended.items():
            self.store.finish(job_id, "failed", error=f"the worker process ended with exit code {process.returncode} "
                                                      "before reporting a result")

    def _launch(self) -> None:
        with self._mutex:
            running = {job_id: self.store.get(job_id) for job_id in self._processes}
            busy = {self._writes(job) for job in running.values() if job} - {None}
            for job in self.store.queued():
                if len(self._processes) >= self.settings.job_workers:
                    return
                target = self._writes(job)
                if target is not None and target in busy:
                    continue
                with open(self._log(job["id"]), "ab") as log:
                    process = subprocess.Popen(
                        [sys.executable, "-m", "lidarplace.service.jobs.worker", self.settings.model_dump_json(),
                         job["id"]],
                        stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True,
                        env=child_environment())
                if not self.store.start(job["id"], process.pid):  # cancelled meanwhile
                    process.kill()
                    process.wait()
                    continue
                self._processes[job["id"]] = process
                busy.add(target)

    def _log(self, job_id: str) -> Path:
        folder = self.settings.jobs_dir / job_id
        folder.mkdir(parents=True, exist_ok=True)
        return folder / WORKER_LOG

    @staticmethod
    def _writes(job: dict) -> str | None:
        kind = KINDS[job["kind"]]
        return kind.writes(kind.params.model_validate(job["params"]))

    # ---- requests ---------------------------------------------------------------------------------------

    def submit(self, kind_name: str, raw_params: dict) -> dict:
        kind = KINDS[kind_name]
        try:
            params = kind.params.model_validate(raw_params)
        except ValidationError as error:
            problems = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in error.errors())
            raise Unprocessable(f"params of a {kind_name} job: {problems}") from None
        for path in kind.sequences(params):
            confined(path, self.settings.roots)
        if kind.check is not None:
            kind.check(params, self.settings)
        return self.store.create(kind_name, params.model_dump())

    def get(self, job_id: str) -> dict:
        job = self.store.get(job_id)
        if job is None:
            raise NotFound(f"no job {job_id!r}")
        return job

    def cancel(self, job_id: str) -> dict:
        job = self.get(job_id)
        if job["state"] in FINAL:
            raise Conflict(f"job {job_id} is {job['state']} already; only queued or running jobs can be cancelled")
        self.store.finish(job_id, "cancelled", message="cancelled on request")
        with self._mutex:
            process = self._processes.pop(job_id, None)
        if process is not None:
            os.killpg(process.pid, signal.SIGTERM)
            process.wait()
        return self.get(job_id)

    def queue_depth(self) -> int:
        return self.store.count("queued")
