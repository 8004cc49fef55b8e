"""One contract for configuration (issue #42, item 3): every configurable part of lidarplace (an encoder's
options, a pose model, registration, a training run) is a pydantic model derived from `Config`: frozen, every
field described, an unknown key refused with the fields it could be. A command takes `--config FILE` (JSON, or
TOML for a name ending in .toml) and `--set KEY=VALUE` (repeatable; a dotted key reaches into a nested model or
dict, e.g. `model.rings=16`), applied in that order over the defaults; `lidarplace config show NAME` prints the
fields with their descriptions and defaults.

It lives outside the stages (as `lidarplace.files` does) so that every stage can import it.
"""

from __future__ import annotations

import json
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, ValidationError


class ConfigError(ValueError):
    """A bad config file, a bad KEY=VALUE assignment or a bad value; the message says what was expected."""


class Config(BaseModel):
    """A configuration: frozen, unknown keys refused. Where `error` is set, a bad value raises that error (the
    part's own, e.g. EncoderError) with one line per problem instead of pydantic's ValidationError."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    error: ClassVar[type[Exception] | None] = None
    # the message for unknown keys: {keys} (the unknown ones), {fields} (the model's), {name} (the model's name)
    unknown: ClassVar[str] = "unknown field(s) {keys}; expected fields of {name}: {fields}"

    def __init__(self, /, **values: Any) -> None:
        if type(self).error is None:
            super().__init__(**values)
            return
        try:
            super().__init__(**values)
        except ValidationError as error:
            raise type(self).error(problems(error, type(self))) from None

    @classmethod
    def model_validate(cls, obj: Any, *args: Any, **kwargs: Any) -> Self:
        if cls.error is None:
            return super().model_validate(obj, *args, **kwargs)
        try:
            return super().model_validate(obj, *args, **kwargs)
        except ValidationError as error:
            raise cls.error(problems(error, cls)) from None

    def updated(self, **fields: Any) -> Self:
        """A copy with `fields` replaced, validated again (unlike `model_copy(update=...)`)."""
        return type(self).model_validate({**self.model_dump(), **fields})


def _model_at(model: type[BaseModel], location: tuple) -> type[BaseModel] | None:
    """The model class at `location` (field names and indices) inside `model`, None when it is not a model."""
    current: Any = model
    for part in location:
        if isinstance(current, type) and issubclass(current, BaseModel):
            if part not in current.model_fields:
                return None
            current = current.model_fields[part].annotation
        else:
            return None
        current = _unwrap(current)
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None


def _unwrap(annotation: Any) -> Any:
    """The model class inside `X | None`, else the annotation."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        models = [a for a in typing.get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
        return models[0] if len(models) == 1 else annotation
    return annotation


def problems(error: ValidationError, model: type[BaseModel]) -> str:
    """One line for all of a ValidationError's problems: 'field.sub: message; ...', unknown keys with the
    fields they could be, a validator's own message as it was raised."""
    lines, unknown = [], {}
    for problem in error.errors():
        location = tuple(problem["loc"])
        if problem["type"] == "extra_forbidden":
            unknown.setdefault(location[:-1], []).append(str(location[-1]))
            continue
        message = problem["msg"]
        for prefix in ("Value error, ", "Assertion failed, "):
            message = message.removeprefix(prefix)
        where = ".".join(map(str, location))
        lines.append(f"{where}: {message}" if where else message)
    for parent, keys in unknown.items():
        inner = _model_at(model, parent)
        fields = list(inner.model_fields) if inner is not None else []
        template = getattr(inner, "unknown", Config.unknown)
        text = template.format(keys=", ".join(keys), fields=", ".join(fields),
                               name=inner.__name__ if inner is not None else "config")
        lines.append(f"{'.'.join(map(str, parent))}: {text}" if parent else text)
    return "; ".join(lines)


def parse_value(text: str) -> Any:
    """A KEY=VALUE's value: JSON where it parses (5, 0.5, true, [1, 2], {"a": 1}, "text"), none or null as
    None, else the text itself."""
    text = text.strip()
    if text.lower() == "none":
        return None
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_assignments(assignments: Iterable[str], error: type[Exception] = ConfigError,
                      example: str = "epochs=5") -> dict[str, Any]:
    """['epochs=5', 'model.rings=16'] -> {'epochs': 5, 'model.rings': 16} (values by `parse_value`)."""
    parsed = {}
    for assignment in assignments:
        key, separator, value = assignment.partition("=")
        if not separator or not key.strip():
            raise error(f"bad assignment {assignment!r}; expected KEY=VALUE, e.g. {example}")
        parsed[key.strip()] = parse_value(value)
    return parsed


def apply_assignments(values: Mapping[str, Any], assignments: Mapping[str, Any]) -> dict[str, Any]:
    """`values` (a config's fields, nested dicts for nested models) with each dotted key of `assignments`
    set: {'model.rings': 16} sets values['model']['rings']."""
    result = json.loads(json.dumps(values, default=_plain)) if values else {}
    for key, value in assignments.items():
        *parents, last = key.split(".")
        target = result
        for part in parents:
            inner = target.get(part)
            if inner is None:
                inner = target[part] = {}
            elif not isinstance(inner, dict):
                raise ConfigError(f"{key}: {part} is a {type(inner).__name__}, not a set of fields")
            target = inner
        target[last] = value
    return result


def _plain(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return value.model_dump(mode="json")
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, tuple | set):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not a config value")


def read_config_file(path: str | Path) -> dict[str, Any]:
    """The fields in a config file: TOML where its name ends in .toml, else JSON; one table (object) of fields."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the config file ({error.strerror})") from None
    try:
        values = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON (or TOML, named .toml)"
        raise ConfigError(f"{path}: not {kind} ({error})") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected an object of config fields, got a {type(values).__name__}")
    return values


def layered(base: Mapping[str, Any] | BaseModel | None = None, file: str | Path | None = None,
            assignments: Iterable[str] | Mapping[str, Any] = (), **given: Any) -> dict[str, Any]:
    """The values of a config in the order they apply: `base` (defaults or a preset), then the `file`'s fields,
    then `given` (a command's own options; None is left out), then the KEY=VALUE `assignments`."""
    values = base.model_dump() if isinstance(base, BaseModel) else dict(base or {})
    values = apply_assignments(values, {})
    if file is not None:
        values = merge(values, read_config_file(file))
    values = merge(values, apply_assignments({}, {k: v for k, v in given.items() if v is not None}))
    if not isinstance(assignments, Mapping):
        assignments = parse_assignments(assignments)
    return apply_assignments(values, assignments)


def merge(values: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """`values` with `over` laid on them, nested dicts key by key (a nested model's fields given in part)."""
    merged = dict(values)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def describe(model: type[BaseModel]) -> dict[str, Any]:
    """Every field of `model`: its type, default and description; a nested model's fields under `fields`."""
    fields = {}
    for name, field in model.model_fields.items():
        entry: dict[str, Any] = {"type": _type_name(field.annotation)}
        if not field.is_required():
            default = field.get_default(call_default_factory=True)
            entry["default"] = json.loads(json.dumps(default, default=_plain))
        else:
            entry["required"] = True
        if field.description:
            entry["description"] = field.description
        nested = _unwrap(field.annotation)
        if isinstance(nested, type) and issubclass(nested, BaseModel):
            entry["fields"] = describe(nested)
        fields[name] = entry
    return fields


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "").replace("pathlib.", "")
