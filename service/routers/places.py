"""/v1/databases/{name}/places: one scan as the body, or a multipart batch; get and delete by id."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import TypeAdapter, ValidationError

from lidarplace.index import Place, PlaceError
from lidarplace.localisation.place_scans import PlaceScans
from lidarplace.service.auth import require_read, require_write
from lidarplace.service.errors import NotFound, Unprocessable
from lidarplace.service.routers.common import databases_of, parse_pose, place_info, settings_of
from lidarplace.service.scans import decode_body, scan_format
from lidarplace.service.schemas import PlaceInfo, PlaceMetadata, PlacesAdded
from lidarplace.timing import Stopwatch

router = APIRouter(prefix="/v1/databases/{name}/places", tags=["places"])

SCAN_BODY = {"requestBody": {"description": "One scan (KITTI .bin, .pcd, .ply, .npy), or multipart/form-data "
                             "with `scans` files and a `metadata` JSON list of {session, frame, timestamp, pose}.",
                             "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
                                         "multipart/form-data": {"schema": {"type": "object", "properties": {
                                             "scans": {"type": "array", "items": {"type": "string",
                                                                                  "format": "binary"}},
                                             "metadata": {"type": "string"}}}}}}}
METADATA_LIST = TypeAdapter(list[PlaceMetadata])


async def _batch(request: Request, format: str | None) -> list[tuple[bytes, str | None, str, PlaceMetadata]]:
    form = await request.form(max_files=1000)
    scans = form.getlist("scans")
    if not scans or any(isinstance(part, str) for part in scans):
        raise Unprocessable("a multipart batch needs one or more file parts named `scans`")
    try:
        metadata = METADATA_LIST.validate_json(form.get("metadata") or "")
    except ValidationError as error:
        raise Unprocessable(f"metadata: expected a JSON list of {{session, frame, timestamp, pose}}: "
                            f"{error.errors()[0]['msg']} at {error.errors()[0]['loc']}") from None
    if len(metadata) != len(scans):
        raise Unprocessable(f"{len(scans)} scans but {len(metadata)} metadata entries; expected one each")
    batch = []
    for part, entry in zip(scans, metadata, strict=True):
        data = await part.read()
        name = part.filename or "scan"
        chosen = scan_format(format, part.content_type)
        batch.append((data, chosen, name, entry))
    return batch


@router.post("", status_code=201, dependencies=[Depends(require_write)], openapi_extra=SCAN_BODY)
async def add_places(
    request: Request,
    name: str,
    session: str | None = Query(None, min_length=1, max_length=256, description="Session of a single scan."),
    frame: int | None = Query(None, ge=0, description="Frame number of a single scan within its session."),
    timestamp: float | None = Query(None, description="Seconds."),
    pose: str | None = Query(None, description="world_T_sensor, 12 (3x4) or 16 comma-separated row-major values."),
    format: str | None = Query(None, description="Scan format; default: from the content type or the bytes."),
) -> PlacesAdded:
    if (request.headers.get("content-type") or "").startswith("multipart/form-data"):
        batch = await _batch(request, format)
    else:
        if session is None or frame is None:
            raise Unprocessable("a single scan needs the query parameters session and frame")
        metadata = PlaceMetadata(session=session, frame=frame, timestamp=timestamp)
        metadata.pose = None if pose is None else parse_pose(pose).reshape(-1).tolist()
        chosen = scan_format(format, request.headers.get("content-type"))
        batch = [(await request.body(), chosen, "body", metadata)]
    poses = [parse_pose(entry.pose, f"{source}: pose") for _, _, source, entry in batch]
    return await run_in_threadpool(_store, request, name, batch, poses)


def _store(request, name, batch, poses) -> PlacesAdded:
    databases, limit = databases_of(request), settings_of(request).max_points
    with databases.reading(name) as database:
        encoder = databases.encoder(database)
    watch = Stopwatch()
    with watch.step("decode"):
        scans = [decode_body(data, chosen, limit, source) for data, chosen, source, _ in batch]
    with watch.step("encode"):
        descriptions = encoder.describe_batch([scan.points for scan in scans])
    places = [Place(session=entry.session, frame=entry.frame, timestamp=entry.timestamp, pose=pose,
                    vector=description.vector, payload=description.payload, source=source)
              for (_, _, source, entry), pose, description in zip(batch, poses, descriptions, strict=True)]
    with watch.step("store"), databases.writer(name) as database:
        kept = PlaceScans(database.path)
        if kept.voxel_size is not None:  # the database keeps place scans for verification: keep these too
            _keep_new_copies(database, kept, batch, scans)
        ids = database.add(places)
    return PlacesAdded(ids=ids, timings_ms=watch.ms)


def _keep_new_copies(database, kept: PlaceScans, batch, scans) -> None:
    """The copies of the batch's places that the database does not hold yet, written before the places are
    committed (under the writer's lock), so that a place stored always has its copy; a copy left by an add that
    failed afterwards belongs to no place and is written again when that place is added. A place held already (an
    add the database refuses) keeps its copy."""
    for _, _, _, entry in batch:
        kept.path(entry.session, entry.frame)  # a session that cannot name a folder: 422, nothing stored
    held = {session: database.frames(session) for session in {entry.session for _, _, _, entry in batch}}
    for (_, _, _, entry), scan in zip(batch, scans, strict=True):
        if entry.frame not in held[entry.session]:
            kept.save(entry.session, entry.frame, scan.xyz, kept.voxel_size)


def _place(request: Request, name: str, place_id: int):
    try:
        with databases_of(request).reading(name) as database:
            return database.get(place_id)
    except PlaceError:
        raise NotFound(f"database {name!r} has no place with id {place_id}") from None


@router.get("/{place_id}", dependencies=[Depends(require_read)])
def get_place(request: Request, name: str, place_id: int) -> PlaceInfo:
    return place_info(_place(request, name, place_id))


@router.delete("/{place_id}", status_code=204, dependencies=[Depends(require_write)])
def delete_place(request: Request, name: str, place_id: int) -> Response:
    _place(request, name, place_id)
    with databases_of(request).writer(name) as database:
        try:
            database.delete([place_id])
        except PlaceError:
            raise NotFound(f"database {name!r} has no place with id {place_id}") from None
    return Response(status_code=204)

