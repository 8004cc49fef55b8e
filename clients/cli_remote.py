"""Commands that talk to a running service: `lidarplace db ...`, `add`, `query`, `job ...`."""

from __future__ import annotations

import json
from contextlib import contextmanager
from pathlib import Path

import httpx
import typer
from tqdm import tqdm

from lidarplace.clients.client import ApiError, LidarplaceClient
from lidarplace.models.encoder import DEFAULT_ENCODER

URL = typer.Option("http://127.0.0.1:8000", "--url", envvar="LIDARPLACE_URL", help="The service's base URL.")
KEY = typer.Option(None, "--api-key", envvar="LIDARPLACE_API_KEY", help="API key (needed for writes and jobs).")

db = typer.Typer(no_args_is_help=True, help="Place databases of a running service.")
job = typer.Typer(no_args_is_help=True, help="Jobs of a running service.")


@contextmanager
def _client(url: str, api_key: str | None):
    try:
        with LidarplaceClient(url, api_key=api_key) as client:
            yield client
    except ApiError as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
    except httpx.HTTPError as error:
        typer.echo(f"error: cannot reach the service at {url}: {error}", err=True)
        raise typer.Exit(code=1) from None


def _print(value) -> None:
    if isinstance(value, list):
        typer.echo(json.dumps([item.model_dump(mode="json") for item in value], indent=2))
    else:
        typer.echo(value.model_dump_json(indent=2))


def _pairs(assignments: list[str]) -> dict:
    values = {}
    for assignment in assignments:
        key, separator, value = assignment.partition("=")
        if not separator or not key:
            typer.echo(f"error: {assignment!r}: expected KEY=VALUE", err=True)
            raise typer.Exit(code=2)
        try:
            values[key] = json.loads(value)
        except json.JSONDecodeError:
            values[key] = value
    return values


@db.command("create")
def db_create(name: str, encoder: str = typer.Option(DEFAULT_ENCODER, help="Encoder of the new database."),
              option: list[str] = typer.Option([], help="Encoder option KEY=VALUE (repeatable)."),
              place_scans: bool = typer.Option(True, help="Keep a copy of each place's scan added, for a verified "
                                               "pose; --no-place-scans keeps none."),
              url: str = URL, api_key: str = KEY) -> None:
    """Create an empty database."""
    with _client(url, api_key) as client:
        _print(client.create_database(name, encoder, _pairs(option), place_scans))


@db.command("list")
def db_list(url: str = URL, api_key: str = KEY) -> None:
    """List the databases with their sizes."""
    with _client(url, api_key) as client:
        _print(client.list_databases())


@db.command("show")
def db_show(name: str, url: str = URL, api_key: str = KEY) -> None:
    """Places, sessions, encoder and size of one database."""
    with _client(url, api_key) as client:
        _print(client.get_database(name))


@db.command("rm")
def db_rm(name: str, url: str = URL, api_key: str = KEY) -> None:
    """Delete a database and every place in it."""
    with _client(url, api_key) as client:
        client.delete_database(name)
    typer.echo(f"deleted {name}")


def add(database: str, scan: Path = typer.Argument(..., exists=True, dir_okay=False),
        session: str = typer.Option(..., help="Session of the place."),
        frame: int = typer.Option(..., min=0, help="Frame number within the session."),
        timestamp: float = typer.Option(None, help="Seconds."),
        pose: str = typer.Option(None, help="world_T_sensor: 12 or 16 comma-separated row-major values."),
        format: str = typer.Option(None, help="Scan format (default: from the file)."),
        url: str = URL, api_key: str = KEY) -> None:
    """Add one scan to a database of a running service."""
    values = None if pose is None else [float(v) for v in pose.split(",")]
    with _client(url, api_key) as client:
        _print(client.add_place(database, scan, session, frame, timestamp, values, format))


def query(scan: Path = typer.Argument(..., exists=True, dir_okay=False),
          database: str = typer.Option("demo", "--db", help="Database to search."),
          top_n: int = typer.Option(5, min=1, help="Places to return."),
          session: list[str] = typer.Option([], help="Only places of this session (repeatable)."),
          format: str = typer.Option(None, help="Scan format (default: from the file)."),
          url: str = URL, api_key: str = KEY) -> None:
    """Query a database of a running service with one scan: the top-N places with poses, and timings."""
    with _client(url, api_key) as client:
        _print(client.query(database, scan, top_n=top_n, format=format, sessions=session or None))


def _wait(client: LidarplaceClient, job_id: str, timeout: float):
    with tqdm(total=100, desc=f"job {job_id}", unit="%", bar_format="{l_bar}{bar}| {n:.0f}% {postfix}") as bar:
        def show(current):
            bar.update(100 * current.progress - bar.n)
            bar.set_postfix_str(f"{current.state} {current.message or ''}".strip())
        return client.wait_job(job_id, timeout=timeout, on_progress=show)


@job.command("submit")
def job_submit(kind: str = typer.Argument(..., help="build or evaluate."),
               param: list[str] = typer.Option([], "--param", "-p", help="Job parameter KEY=VALUE (repeatable)."),
               wait: bool = typer.Option(False, help="Wait for the job, with a progress bar."),
               timeout: float = typer.Option(3600.0, help="Seconds to wait at most."),
               url: str = URL, api_key: str = KEY) -> None:
    """Submit a job, e.g. `job submit build -p sequence=demo/00 -p database=mine`."""
    with _client(url, api_key) as client:
        submitted = client.submit_job(kind, **_pairs(param))
        _print(_wait(client, submitted.id, timeout) if wait else submitted)


@job.command("show")
def job_show(job_id: str = typer.Argument(None, help="A job id; all jobs without one."),
             url: str = URL, api_key: str = KEY) -> None:
    """State, progress and result of a job (or the list of jobs)."""
    with _client(url, api_key) as client:
        _print(client.get_job(job_id) if job_id else client.list_jobs())


@job.command("wait")
def job_wait(job_id: str, timeout: float = typer.Option(3600.0, help="Seconds to wait at most."),
             url: str = URL, api_key: str = KEY) -> None:
    """Wait for a job with a progress bar; exit 1 unless it succeeded."""
    with _client(url, api_key) as client:
        final = _wait(client, job_id, timeout)
    _print(final)
    if final.state != "succeeded":
        raise typer.Exit(code=1)


@job.command("cancel")
def job_cancel(job_id: str, url: str = URL, api_key: str = KEY) -> None:
    """Cancel a queued or running job."""
    with _client(url, api_key) as client:
        _print(client.cancel_job(job_id))


def register(app: typer.Typer) -> None:
    app.add_typer(db, name="db")
    app.add_typer(job, name="job")
    app.command()(add)
    app.command()(query)
