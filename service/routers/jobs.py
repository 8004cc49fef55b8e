"""/v1/jobs: submit, list, show, cancel; a job's artifacts (report.json, plots) under .../artifacts."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from lidarplace.service.auth import require_read, require_write
from lidarplace.service.errors import NotFound
from lidarplace.service.jobs.manager import JobManager
from lidarplace.service.jobs.paths import artifact_names
from lidarplace.service.schemas import Job, JobCreate

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def manager_of(request: Request) -> JobManager:
    return request.app.state.jobs


def _artifacts(request: Request, job_id: str) -> list[str]:
    return artifact_names(manager_of(request).settings.jobs_dir / job_id)


def _job(request: Request, record: dict) -> Job:
    fields = {key: value for key, value in record.items() if key != "pid"}
    return Job(**fields, artifacts=_artifacts(request, record["id"]))


@router.post("", status_code=201, dependencies=[Depends(require_write)])
async def submit_job(request: Request, body: JobCreate) -> Job:
    record = await run_in_threadpool(manager_of(request).submit, body.kind, body.params)
    return _job(request, record)


@router.get("", dependencies=[Depends(require_read)])
def list_jobs(request: Request) -> list[Job]:
    return [_job(request, record) for record in manager_of(request).store.list()]


@router.get("/{job_id}", dependencies=[Depends(require_read)])
def get_job(request: Request, job_id: str) -> Job:
    return _job(request, manager_of(request).get(job_id))


@router.delete("/{job_id}", dependencies=[Depends(require_write)])
def cancel_job(request: Request, job_id: str) -> Job:
    return _job(request, manager_of(request).cancel(job_id))


@router.get("/{job_id}/artifacts", dependencies=[Depends(require_read)])
def list_artifacts(request: Request, job_id: str) -> list[str]:
    manager_of(request).get(job_id)
    return _artifacts(request, job_id)


@router.get("/{job_id}/artifacts/{artifact:path}", dependencies=[Depends(require_read)], response_class=FileResponse)
def get_artifact(request: Request, job_id: str, artifact: str) -> FileResponse:
    manager_of(request).get(job_id)
    if artifact not in _artifacts(request, job_id):  # only names listed, so no path can lead elsewhere
        raise NotFound(f"job {job_id} has no artifact {artifact!r}; it has {', '.join(_artifacts(request, job_id))}")
    return FileResponse(manager_of(request).settings.jobs_dir / job_id / artifact)
