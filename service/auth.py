"""API keys: only their sha256 digests are stored (DATA/api_keys.json, or the api_key_hashes setting).
Writes and jobs always need a key; reads need one when `read_auth` is set. A key travels in the `X-API-Key`
header or as `Authorization: Bearer KEY`."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import time
from pathlib import Path

from fastapi import Request

from lidarplace.files import write_atomic
from lidarplace.service.errors import Forbidden, Unauthenticated
from lidarplace.service.settings import Settings

KEYS_FILE = "api_keys.json"


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def _stored(data: Path) -> list[dict]:
    path = data / KEYS_FILE
    if not path.is_file():
        return []
    return json.loads(path.read_text())["keys"]


def create_api_key(data: str | os.PathLike, name: str) -> str:
    """A new random key, of which only the digest is stored; the key itself is returned once."""
    data = Path(data)
    if not name or len(name) > 64:
        raise ValueError(f"a key name of 1 to 64 characters is expected, got {name!r}")
    key = "lp_" + secrets.token_urlsafe(32)
    keys = [entry for entry in _stored(data) if entry["name"] != name]
    keys.append({"name": name, "sha256": hash_key(key), "created": time.time()})
    data.mkdir(parents=True, exist_ok=True)
    write_atomic(data / KEYS_FILE, json.dumps({"keys": keys}, indent=2).encode())
    return key


def accepted_hashes(settings: Settings) -> list[str]:
    return [entry["sha256"] for entry in _stored(settings.data)] + list(settings.api_key_hashes)


def presented_key(request: Request) -> str | None:
    key = request.headers.get("x-api-key") or None
    if key is None:
        scheme, _, token = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and token:
            key = token.strip()
    return key


def check_key(request: Request, settings: Settings) -> None:
    key = presented_key(request)
    hashes = accepted_hashes(settings)
    if key is None:
        hint = "" if hashes else " (none is configured: create one with `lidarplace apikey create NAME`)"
        raise Unauthenticated(f"this request needs an API key in the X-API-Key header{hint}")
    digest = hash_key(key)
    if not any(hmac.compare_digest(digest, accepted) for accepted in hashes):
        raise Forbidden("the API key is not valid; expected one created with `lidarplace apikey create`")


def require_write(request: Request) -> None:
    check_key(request, request.app.state.settings)


def require_read(request: Request) -> None:
    settings = request.app.state.settings
    if settings.read_auth:
        check_key(request, settings)
