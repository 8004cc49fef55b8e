"""The named evaluation protocols of the field, as presets whose every field can be overridden.

Two kinds:

- ``across-sessions`` (PointNetVLAD / MinkLoc3D, Wild-Places inter-sequence): every query of one session is
  matched against the whole database of another; queries without a positive are skipped.
- ``within-sequence`` (LoGG3D-Net, Wild-Places intra-sequence): loop closure inside one sequence; a frame is a
  query once ``time_exclusion`` seconds have passed since the start, and its database is the frames at least
  ``time_exclusion`` seconds older.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class ProtocolError(ValueError):
    """An unknown protocol, an unknown field or a bad value for one."""


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    kind: Literal["across-sessions", "within-sequence"]
    positive_radius: float = Field(gt=0, description="metres: a database frame this close to the query is a positive")
    strict_radius: bool = Field(False, description="a positive is closer than the radius (<) rather than at most (<=)")
    position_dims: int = Field(ge=2, le=3, description="distances on world x, y (2) or x, y, z (3)")
    ignore_radius: float | None = Field(
        None, description="within-sequence: a predicted match farther than positive_radius but not farther than "
                          "this counts neither as TP nor as FP; None: every wrong match is an FP")
    time_exclusion: float = Field(0.0, ge=0, description="within-sequence: seconds a database frame must be older")
    queries_from: float = Field(0.0, ge=0, description="within-sequence: seconds after the first frame before which "
                                "no frame is a query (they stay in the database), e.g. the part a model was "
                                "fine-tuned on")
    num_recall: int = Field(25, ge=1, description="recall@N is reported for N = 1..num_recall")
    num_thresholds: int = Field(1000, ge=1, description="points of the precision-recall sweep")
    threshold_min: float = Field(0.001, description="smallest distance threshold of the sweep")
    threshold_max: float = Field(1.0, description="largest distance threshold of the sweep")

    @model_validator(mode="after")
    def _consistent(self) -> Protocol:
        if self.threshold_max < self.threshold_min:
            raise ValueError(f"threshold_max ({self.threshold_max}) is below threshold_min ({self.threshold_min})")
        if self.ignore_radius is not None and self.ignore_radius <= self.positive_radius:
            raise ValueError(f"ignore_radius ({self.ignore_radius}) must exceed positive_radius "
                             f"({self.positive_radius})")
        if self.kind == "within-sequence" and self.time_exclusion <= 0:
            raise ValueError("within-sequence protocols need time_exclusion > 0, or a frame would match itself")
        if self.kind == "across-sessions" and (self.ignore_radius is not None or self.time_exclusion != 0
                                               or self.queries_from != 0):
            raise ValueError("across-sessions protocols have no ignore band, time exclusion or query start; "
                             "set ignore_radius=none, time_exclusion=0 and queries_from=0")
        return self

    def describe(self) -> str:
        radius = f"{'<' if self.strict_radius else '<='} {self.positive_radius:g} m ({self.position_dims}-D)"
        if self.kind == "across-sessions":
            return f"{self.name}: across sessions, positive {radius}"
        band = f", ignore band to {self.ignore_radius:g} m" if self.ignore_radius is not None else ""
        start = f", queries from {self.queries_from:g} s" if self.queries_from else ""
        return f"{self.name}: within one sequence, positive {radius}, {self.time_exclusion:g} s exclusion{band}{start}"


_LOOP_CLOSURE = dict(kind="within-sequence", positive_radius=3.0, position_dims=3, ignore_radius=20.0)

PRESETS: dict[str, Protocol] = {
    protocol.name: protocol
    for protocol in (
        Protocol(name="pnv", kind="across-sessions", positive_radius=25.0, position_dims=2),
        Protocol(name="wildplaces-inter", kind="across-sessions", positive_radius=3.0, position_dims=2),
        Protocol(name="kitti-logg3d", time_exclusion=30.0, **_LOOP_CLOSURE),
        Protocol(name="mulran-logg3d", time_exclusion=90.0, **_LOOP_CLOSURE),
        # Wild-Places' intra-sequence script sweeps np.linspace(0, 1, 1000), not [0.001, 1].
        Protocol(name="wildplaces-intra", kind="within-sequence", positive_radius=3.0, strict_radius=True,
                 position_dims=2, time_exclusion=600.0, threshold_min=0.0),
    )
}


def get_protocol(name: str, overrides: dict[str, Any] | None = None) -> Protocol:
    """The preset `name` with `overrides` (field -> value, strings are converted) applied."""
    if name not in PRESETS:
        raise ProtocolError(f"unknown protocol {name!r}; expected one of {', '.join(PRESETS)}")
    overrides = dict(overrides or {})
    unknown = sorted(set(overrides) - set(Protocol.model_fields))
    if unknown:
        raise ProtocolError(f"unknown protocol field(s) {', '.join(map(repr, unknown))}; "
                            f"expected some of {', '.join(Protocol.model_fields)}")
    if "name" in overrides or "kind" in overrides:
        raise ProtocolError("name and kind identify a preset and cannot be overridden")
    values = PRESETS[name].model_dump() | {
        key: None if isinstance(value, str) and value.lower() in ("none", "null") else value
        for key, value in overrides.items()
    }
    try:
        return Protocol.model_validate(values)
    except ValidationError as error:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'protocol'}: {e['msg']}" for e in error.errors())
        raise ProtocolError(f"bad override for protocol {name!r}: {problems}") from None


def parse_overrides(assignments: list[str]) -> dict[str, str]:
    """['positive_radius=5', ...] -> {'positive_radius': '5', ...}"""
    overrides = {}
    for assignment in assignments:
        key, sep, value = assignment.partition("=")
        if not sep or not key.strip():
            raise ProtocolError(f"bad override {assignment!r}; expected FIELD=VALUE, e.g. positive_radius=5")
        overrides[key.strip()] = value.strip()
    return overrides
