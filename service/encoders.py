"""Which encoder a database needs, and how to build it again.

A manifest records the encoder's name, config and config hash; for ScanContext the config is also what
builds it again, but a learned encoder's config comes from its checkpoint, whose folder the manifest does not
name. So the service remembers the name and options a database was created with beside it (`service.json`)
and builds the encoder from those, falling back to the manifest's config; either way the config hash must
match the manifest's. A `checkpoint` option must lie under the job roots or the data directory; `job:ID` names
the checkpoint of a succeeded adapt or train job, and the folder it names is what the service records.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from lidarplace.files import write_atomic
from lidarplace.models.encoder import Encoder, encoder_from_identity, get_encoder
from lidarplace.service.errors import Conflict, Unprocessable
from lidarplace.service.jobs.paths import confined
from lidarplace.service.jobs.store import JOBS_DB, JobStore
from lidarplace.service.settings import Settings

SIDECAR = "service.json"
JOB_PREFIX = "job:"


def checked_options(options: dict[str, Any], settings: Settings) -> dict[str, Any]:
    """`options` with a checkpoint folder (or `job:ID`) resolved inside the allowed roots."""
    if "checkpoint" not in options:
        return dict(options)
    raw = str(options["checkpoint"])
    if raw.startswith(JOB_PREFIX):
        raw = job_checkpoint(raw.removeprefix(JOB_PREFIX), settings)
    roots = [*settings.roots, settings.data.resolve()]
    return {**options, "checkpoint": str(confined(raw, roots, "checkpoint"))}


def job_checkpoint(job_id: str, settings: Settings) -> str:
    """The checkpoint folder of a succeeded adapt job (where its adapted weights won) or train job (its best)."""
    job = JobStore(settings.data / JOBS_DB).get(job_id) if job_id else None
    if job is None or job["kind"] not in ("adapt", "train"):
        kind = "" if job is None else f" (job {job_id} is a {job['kind']} job)"
        raise Unprocessable(f"checkpoint {JOB_PREFIX}{job_id}: expected job:ID of an adapt or train job{kind}")
    if job["state"] != "succeeded":
        raise Conflict(f"checkpoint {JOB_PREFIX}{job_id}: the {job['kind']} job is {job['state']}; its checkpoint "
                       "exists once it succeeded" + (f" ({job['error']})" if job["error"] else ""))
    if job["kind"] == "train":
        return job["result"]["best"]
    if job["result"]["checkpoint"] is None:
        raise Conflict(f"checkpoint {JOB_PREFIX}{job_id}: the adapt job kept the bundled weights (the adapted ones "
                       "did not beat them on the check part: see its reasons); build without a checkpoint, with the "
                       f"options of its build_job {job['result'].get('build_job', {}).get('options', {})}, or give "
                       f"the adapted weights' folder {job['result']['adapted_weights']} to use them anyway")
    return job["result"]["checkpoint"]


def new_encoder(name: str, options: dict[str, Any], settings: Settings) -> Encoder:
    try:
        return get_encoder(name, **checked_options(options, settings))
    except ValueError as error:
        raise Unprocessable(f"options {options} of encoder {name!r}: {error}") from None


def remember(database_path: Path, name: str, options: dict[str, Any], settings: Settings) -> None:
    if not (database_path / SIDECAR).is_file():
        recorded = {"encoder": name, "options": checked_options(options, settings)}
        write_atomic(database_path / SIDECAR, json.dumps(recorded, indent=2).encode())


def database_encoder(database_path: Path, manifest: dict[str, Any]) -> Encoder:
    """The encoder that built the database (from the options the service recorded, or from the manifest for a
    database built outside the service); 409 when this service cannot build it again."""
    sidecar = database_path / SIDECAR
    options = json.loads(sidecar.read_text())["options"] if sidecar.is_file() else None
    try:
        return encoder_from_identity(manifest["encoder"], options)
    except ValueError as error:
        raise Conflict(f"database {database_path.name!r}: {error}; "
                       "rebuild the database with this service's encoder") from None
