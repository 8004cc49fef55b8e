"""/v1/databases and /v1/encoders."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool

from lidarplace.models.encoder import available_encoders
from lidarplace.service.auth import require_read, require_write
from lidarplace.service.errors import NotFound
from lidarplace.service.routers.common import databases_of, settings_of
from lidarplace.service.schemas import DatabaseCreate, DatabaseInfo, EncoderIdentity, Trajectory

router = APIRouter(prefix="/v1", tags=["databases"])


def database_info(request: Request, name: str) -> DatabaseInfo:
    databases = databases_of(request)
    with databases.reading(name) as database:
        return DatabaseInfo(name=name, places=len(database), sessions=database.sessions(),
                            encoder=EncoderIdentity(**database.manifest["encoder"]),
                            index_type=database.index_kind, size_bytes=databases.size_bytes(name))


@router.get("/encoders", dependencies=[Depends(require_read)])
def list_encoders() -> list[str]:
    """The encoders a database can be created with."""
    return available_encoders()


@router.post("/databases", status_code=201, dependencies=[Depends(require_write)])
async def create_database(request: Request, body: DatabaseCreate) -> DatabaseInfo:
    await run_in_threadpool(databases_of(request).create, body.name, body.encoder, body.options,
                            settings_of(request), body.index, body.place_scans)
    return await run_in_threadpool(database_info, request, body.name)


@router.get("/databases", dependencies=[Depends(require_read)])
def list_databases(request: Request) -> list[DatabaseInfo]:
    listed = []
    for name in databases_of(request).names():
        try:
            listed.append(database_info(request, name))
        except NotFound:  # deleted since it was listed
            continue
    return listed


@router.get("/databases/{name}", dependencies=[Depends(require_read)])
def get_database(request: Request, name: str) -> DatabaseInfo:
    return database_info(request, name)


@router.get("/databases/{name}/trajectory", dependencies=[Depends(require_read)])
def get_trajectory(request: Request, name: str) -> Trajectory:
    """Where the database's places are: id, session, frame, time and world x, y of each place with a pose."""
    with databases_of(request).reading(name) as database:
        rows = database.trajectory()
    columns = [list(column) for column in zip(*rows, strict=True)] or [[] for _ in Trajectory.model_fields]
    return Trajectory(**dict(zip(Trajectory.model_fields, columns, strict=True)))


@router.delete("/databases/{name}", status_code=204, dependencies=[Depends(require_write)])
def delete_database(request: Request, name: str) -> Response:
    databases_of(request).delete(name)
    return Response(status_code=204)
