"""The error model: every refusal is a 4xx (a 503 where the service, or a Milvus server it uses, cannot answer
now) with a JSON body {"error": kind, "detail": what was wrong and what was expected}; a 500 is a bug."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from lidarplace.evaluation.groundtruth import GroundTruthError
from lidarplace.evaluation.protocols import ProtocolError
from lidarplace.evaluation.scoring import EvaluationError
from lidarplace.index.errors import (
    DatabaseExistsError,
    DatabaseNotFoundError,
    EncoderMismatchError,
    PlaceError,
    RankingMismatchError,
    WriterBusyError,
)
from lidarplace.index.milvus import MilvusError
from lidarplace.localisation.locate import PoseMethodError
from lidarplace.localisation.place_scans import MissingPlaceScan
from lidarplace.localisation.verify import VerificationError
from lidarplace.models.encoder import EncoderError
from lidarplace.models.pose_common import PoseModelError, WindowError
from lidarplace.scans.errors import InputError


class ApiError(Exception):
    """A refusal with its status code; `kind` names it in the response body."""

    status = 400
    kind = "bad_request"

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class MalformedScan(ApiError):
    status, kind = 400, "malformed_scan"


class Unauthenticated(ApiError):
    status, kind = 401, "unauthenticated"


class Forbidden(ApiError):
    status, kind = 403, "forbidden"


class NotFound(ApiError):
    status, kind = 404, "not_found"


class Conflict(ApiError):
    status, kind = 409, "conflict"


class TooLarge(ApiError):
    status, kind = 413, "too_large"


class Unprocessable(ApiError):
    status, kind = 422, "invalid_request"


class Unavailable(ApiError):
    """A service this one depends on (a Milvus server) does not answer."""

    status, kind = 503, "unavailable"
    retry_after_s = 5


def error_body(kind: str, detail) -> dict:
    return {"error": kind, "detail": detail}


def _respond(error: ApiError) -> JSONResponse:
    headers = {"WWW-Authenticate": "ApiKey"} if error.status == 401 else None
    if getattr(error, "retry_after_s", None):
        headers = {"Retry-After": str(error.retry_after_s)}
    return JSONResponse(error_body(error.kind, error.detail), status_code=error.status, headers=headers)


# Errors of the stages below, by what they mean to a client. Order matters: subclasses first.
TRANSLATED: list[tuple[type[Exception], type[ApiError]]] = [
    (DatabaseNotFoundError, NotFound),
    (DatabaseExistsError, Conflict),
    (EncoderMismatchError, Conflict),
    (RankingMismatchError, Conflict),
    (WriterBusyError, Conflict),
    (PoseMethodError, Conflict),
    (MissingPlaceScan, Conflict),
    (VerificationError, Conflict),
    (WindowError, Unprocessable),  # before PoseModelError, its base
    (PoseModelError, MalformedScan),  # a scan the database's pose model cannot take
    (InputError, MalformedScan),
    (PlaceError, Unprocessable),
    (EncoderError, Unprocessable),
    (ProtocolError, Unprocessable),
    (GroundTruthError, Unprocessable),
    (EvaluationError, Unprocessable),
    (MilvusError, Unavailable),
]


def translate(error: Exception) -> ApiError | None:
    for source, target in TRANSLATED:
        if isinstance(error, source):
            return target(str(error))
    return None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def api_error(_: Request, error: ApiError) -> JSONResponse:
        return _respond(error)

    for source, _ in TRANSLATED:
        @app.exception_handler(source)
        async def stage_error(_: Request, error: Exception) -> JSONResponse:
            return _respond(translate(error))

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, error: RequestValidationError) -> JSONResponse:
        problems = [
            {"where": ".".join(str(part) for part in problem["loc"]), "problem": problem["msg"]}
            for problem in error.errors()
        ]
        return JSONResponse(error_body("invalid_request", problems), status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, error: StarletteHTTPException) -> JSONResponse:
        kinds = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 413: "too_large"}
        kind = kinds.get(error.status_code, "http_error")
        return JSONResponse(error_body(kind, error.detail), status_code=error.status_code, headers=error.headers)
