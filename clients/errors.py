"""Turning bad input into a one-line message and a non-zero exit, never a traceback."""

from __future__ import annotations

from contextlib import contextmanager

import typer

from lidarplace.scans.errors import InputError
from lidarplace.scans.sensors import UnknownSensorError

INPUT_ERRORS = (InputError, UnknownSensorError, FileNotFoundError, PermissionError)


class UsageError(ValueError):
    """Command-line options that do not go together."""


@contextmanager
def exit_on_input_error():
    try:
        yield
    except INPUT_ERRORS as error:
        typer.echo(f"error: {error}", err=True)
        raise typer.Exit(code=2) from None
