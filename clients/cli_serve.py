"""`lidarplace serve`: run the HTTP service; `lidarplace apikey create`: a key for writes and jobs."""

from __future__ import annotations

from pathlib import Path

import typer

apikey = typer.Typer(no_args_is_help=True, help="API keys of the service (only their hashes are stored).")


def serve(
    host: str = typer.Option("127.0.0.1", help="Address to listen on."),
    port: int = typer.Option(8000, help="Port to listen on."),
    data: Path = typer.Option(None, help="Data directory (default: setting LIDARPLACE_DATA, else ./var)."),
) -> None:
    """Start the HTTP service (OpenAPI at /docs); on first start it builds the demo database."""
    from lidarplace.service.threads import set_openmp_defaults

    set_openmp_defaults()  # before torch loads (lidarplace.service.threads says why)
    import uvicorn

    from lidarplace.service.app import create_app
    from lidarplace.service.settings import Settings

    settings = Settings() if data is None else Settings(data=data)
    uvicorn.run(create_app(settings), host=host, port=port)


@apikey.command("create")
def create_key(
    name: str = typer.Argument(..., help="A name for the key (creating it again replaces it)."),
    data: Path = typer.Option(None, help="Data directory (default: setting LIDARPLACE_DATA, else ./var)."),
) -> None:
    """Print a new API key once; its sha256 goes to DATA/api_keys.json."""
    from lidarplace.service.auth import create_api_key
    from lidarplace.service.settings import Settings

    typer.echo(create_api_key(Settings().data if data is None else data, name))
