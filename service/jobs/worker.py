"""One job in its own process: `python -m lidarplace.service.jobs.worker SETTINGS_JSON JOB_ID`.

The worker dies with the service (PR_SET_PDEATHSIG), so a job is never left running unseen after a restart."""

from __future__ import annotations

import ctypes
import signal
import sys
import traceback

from lidarplace.models.allocator import keep_freed_memory
from lidarplace.service.jobs.kinds import KINDS, Context
from lidarplace.service.jobs.store import JOBS_DB, JobStore
from lidarplace.service.settings import Settings

PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def run(settings: Settings, job_id: str) -> None:
    store = JobStore(settings.data / JOBS_DB)
    job = store.get(job_id)
    kind = KINDS[job["kind"]]
    artifacts = settings.jobs_dir / job_id
    artifacts.mkdir(parents=True, exist_ok=True)
    context = Context(settings, artifacts, lambda fraction, message: store.progress(job_id, fraction, message))
    try:
        result = kind.run(kind.params.model_validate(job["params"]), context)
    except Exception as error:  # every failure is the job's result, told to whoever asks for the job
        detail = getattr(error, "detail", None) or str(error)
        store.finish(job_id, "failed", error=f"{type(error).__name__}: {detail}",
                     message=traceback.format_exc(limit=3).splitlines()[-1])
        return
    store.finish(job_id, "succeeded", result=result, message="done")


def main() -> None:
    die_with_parent()
    keep_freed_memory()  # process-wide, so set at the job process's entry (models/allocator.py)
    settings_json, job_id = sys.argv[1], sys.argv[2]
    run(Settings.model_validate_json(settings_json), job_id)


if __name__ == "__main__":
    main()
