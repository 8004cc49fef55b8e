"""Parsing KEY=VALUE command-line options, and the encoder they and a sensor profile give."""

from __future__ import annotations

import json
from collections.abc import Callable

import typer

from lidarplace.models.encoder import Encoder, EncoderError, get_encoder
from lidarplace.scans.sensors import get_sensor


def encoder_options(pairs: list[str]) -> dict:
    """['dim=128', 'name=x'] -> {'dim': 128, 'name': 'x'}: values are JSON where they parse, else strings."""
    options = {}
    for pair in pairs:
        key, separator, value = pair.partition("=")
        if not separator or not key.strip():
            raise EncoderError(f"encoder option {pair!r}: expected KEY=VALUE, e.g. mounting_height=1.73")
        try:
            options[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            options[key.strip()] = value.strip()
    return options


def encoder_spec(spec: str) -> tuple[str, dict]:
    """'NAME[=CHECKPOINT_FOLDER][,KEY=VALUE...]' (a benchmark's encoder) -> the name and its options."""
    head, *pairs = spec.split(",")
    name, _, checkpoint = head.partition("=")
    return name, encoder_options(pairs) | ({"checkpoint": checkpoint} if checkpoint else {})


def encoder_for_sensor(name: str, options: dict, sensor: str | None, warn: Callable[[str], None]) -> Encoder:
    """The encoder `name` with `options`; for a `sensor` profile that sees less than 360 degrees around (a
    Livox Avia: 70.4), with that field of view as `fov_deg` unless the options set one. An encoder that takes
    no field of view (logpr) is built without it, and `warn` says so."""
    if sensor is None:
        return get_encoder(name, **options)
    fov_deg = get_sensor(sensor).horizontal_fov_deg
    if fov_deg >= 360 or "fov_deg" in options:
        return get_encoder(name, **options)
    try:
        return get_encoder(name, **options, fov_deg=fov_deg)
    except EncoderError:
        encoder = get_encoder(name, **options)
        warn(f"encoder {name!r} takes no field of view: it encodes the {sensor} scans ({fov_deg:g} degrees "
             "ahead) as if they came from all around")
        return encoder


def echo_warning(message: str) -> None:
    typer.echo(f"warning: {message}", err=True)
