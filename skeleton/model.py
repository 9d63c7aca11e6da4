"""Body models: a tree of named segments with lengths and axes, loaded from JSON or TOML.

A body model is validated with pydantic; a bad file raises :class:`BodyModelError` whose
message names the field (and, for a file, the line) that is wrong.  The presets in
``skeleton/presets/`` are written for a subject 1 m tall (lengths are fractions of body height,
Drillis & Contini 1966 as tabulated by Winter; see docs/skeleton.md) and are scaled to the
subject's height by :func:`load_preset`.  Lengths measured on the subject replace scaled ones
with :meth:`BodyModel.with_lengths` (checked by :func:`check_lengths`; the model lists them in
``measured`` and keeps them in metres when rescaled); anthropometry files that carry them are
:mod:`skeleton.anthropometry`.

Segment frames (docs/skeleton.md): with the subject standing in the N-pose, every segment frame
is aligned with the body heading frame — x forward, y to the subject's left, z up.  A segment's
``axis`` is the unit vector, in its own frame, from its proximal joint to its distal end.

This module only describes bodies: it must never import the server or the API, and it never
touches sensor data.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

PRESET_DIR = Path(__file__).resolve().parent / "presets"
PRESETS = ("full_body", "lower_body", "upper_body", "arm")
NAME_RE = r"^[a-z0-9_]+$"
MIN_HEIGHT_M = 0.5  # subject heights a body model is scaled to (the API and the runtime use these)
MAX_HEIGHT_M = 2.5
MIN_LENGTH_M = 0.02  # a measured segment length (the API, the runtime and anthropometry files use these)
MAX_LENGTH_M = 1.2
MAX_LENGTHS = 64     # measured lengths given at once (more segments than any preset has)

Vec3 = tuple[float, float, float]


class BodyModelError(ValueError):
    """A body model (file, dict or preset request) is invalid; ``str(err)`` says where and why."""


class _TreeError(ValueError):
    """A structural error of the segment tree, tied to one segment (index and name)."""

    def __init__(self, index: int, name: str, message: str):
        super().__init__(f"segments[{index}] ({name!r}): {message}")
        self.index = index
        self.name = name


def _unit(v: Vec3, what: str) -> Vec3:
    n = math.sqrt(sum(c * c for c in v))
    if not all(math.isfinite(c) for c in v) or n < 1e-9:
        raise ValueError(f"{what} must be a finite non-zero 3-vector, got {list(v)}")
    return (v[0] / n, v[1] / n, v[2] / n)


class Segment(BaseModel):
    """One rigid segment of the body."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(pattern=NAME_RE, description="segment name, [a-z0-9_]+")
    parent: str | None = Field(default=None, description="parent segment; None for the root")
    length: float = Field(gt=0.0, allow_inf_nan=False, description="proximal joint to distal end, metres")
    axis: Vec3 = Field(description="unit vector in the segment frame from proximal joint to distal end")
    offset: Vec3 | None = Field(
        default=None,
        description="position of this segment's proximal joint in the parent frame, relative to the "
        "parent's proximal joint, metres; default: the parent's distal end (parent.length · parent.axis)",
    )
    sensor_normal: Vec3 | None = Field(
        default=None,
        description="direction, in the segment frame, in which the sensor's +z axis points when worn "
        "as documented (out of the skin); needed only on the segment the calibration heading comes from",
    )

    @field_validator("axis")
    @classmethod
    def _axis_unit(cls, v: Vec3) -> Vec3:
        return _unit(v, "axis")

    @field_validator("sensor_normal")
    @classmethod
    def _normal_unit(cls, v: Vec3 | None) -> Vec3 | None:
        return None if v is None else _unit(v, "sensor_normal")

    @field_validator("offset")
    @classmethod
    def _offset_finite(cls, v: Vec3 | None) -> Vec3 | None:
        if v is not None and not all(math.isfinite(c) for c in v):
            raise ValueError(f"offset must be finite, got {list(v)}")
        return v


class BodyModel(BaseModel):
    """A tree of segments for a subject of height ``height_m``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(pattern=NAME_RE)
    description: str = ""
    height_m: float = Field(gt=0.0, allow_inf_nan=False, description="subject height these lengths are for")
    root_height: float = Field(
        ge=0.0, allow_inf_nan=False,
        description="height above the floor of the root segment's proximal joint in the N-pose, metres",
    )
    segments: tuple[Segment, ...] = Field(min_length=1)
    measured: tuple[str, ...] | None = Field(
        default=None,
        description="segments whose length was measured on the subject (kept, in metres, when the model "
                    "is rescaled); None or absent: every length is proportional to height_m",
    )

    @model_validator(mode="after")
    def _check_tree(self) -> "BodyModel":
        index: dict[str, int] = {}
        for i, seg in enumerate(self.segments):
            if seg.name in index:
                raise _TreeError(i, seg.name, f"duplicate segment name (first defined at segments[{index[seg.name]}])")
            index[seg.name] = i
        roots = [i for i, s in enumerate(self.segments) if s.parent is None]
        if not roots:
            raise _TreeError(0, self.segments[0].name, "no root segment: exactly one segment must have parent null")
        if len(roots) > 1:
            names = ", ".join(repr(self.segments[i].name) for i in roots)
            raise _TreeError(roots[1], self.segments[roots[1]].name, f"two roots ({names}): exactly one segment may have no parent")
        for i, seg in enumerate(self.segments):
            if seg.parent is not None and seg.parent not in index:
                raise _TreeError(i, seg.name, f"unknown parent {seg.parent!r}")
            if seg.parent is None and seg.offset is not None:
                raise _TreeError(i, seg.name, "the root segment takes no offset (its position is the root position)")
        for i, seg in enumerate(self.segments):
            seen = {seg.name}
            cur = seg.parent
            while cur is not None:
                if cur in seen:
                    raise _TreeError(i, seg.name, f"cycle in the parent chain through {cur!r}")
                seen.add(cur)
                cur = self.segments[index[cur]].parent
        for name in self.measured or ():
            if name not in index:
                raise ValueError(f"measured names {name!r}, which is no segment of the model")
        return self

    # --- queries ----------------------------------------------------------------------------
    @cached_property
    def _index(self) -> dict[str, int]:
        return {s.name: i for i, s in enumerate(self.segments)}

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)

    @property
    def root(self) -> Segment:
        return next(s for s in self.segments if s.parent is None)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def segment(self, name: str) -> Segment:
        try:
            return self.segments[self._index[name]]
        except KeyError:
            raise KeyError(f"body model {self.name!r} has no segment {name!r} (segments: {', '.join(self.names)})") from None

    def children(self, name: str) -> tuple[Segment, ...]:
        return tuple(s for s in self.segments if s.parent == name)

    @cached_property
    def order(self) -> tuple[str, ...]:
        """Segment names with every parent before its children (root first)."""
        out: list[str] = []
        todo = [self.root.name]
        while todo:
            name = todo.pop(0)
            out.append(name)
            todo.extend(c.name for c in self.children(name))
        return tuple(out)

    @cached_property
    def anatomical_order(self) -> tuple[str, ...]:
        """Segment names root first, then down each chain to its end before the next chain
        (depth first; sibling chains in the order the model lists them): for ``full_body``
        pelvis, torso, head, upper_arm_l, forearm_l, hand_l, upper_arm_r, …, thigh_r, shank_r,
        foot_r.  Exports list segments in this order."""
        out: list[str] = []
        todo = [self.root.name]
        while todo:
            name = todo.pop()
            out.append(name)
            todo.extend(reversed([c.name for c in self.children(name)]))
        return tuple(out)

    def offset_of(self, name: str) -> np.ndarray:
        """Proximal joint of ``name`` in its parent's frame (m); zeros for the root."""
        seg = self.segment(name)
        if seg.parent is None:
            return np.zeros(3)
        if seg.offset is not None:
            return np.asarray(seg.offset, dtype=float)
        parent = self.segment(seg.parent)
        return parent.length * np.asarray(parent.axis, dtype=float)

    def heading_segment(self) -> Segment:
        """Where the calibration heading comes from: pelvis, else torso, else the root."""
        for name in ("pelvis", "torso"):
            if name in self:
                return self.segment(name)
        return self.root

    def scaled(self, height_m: float) -> "BodyModel":
        """The same model for a subject ``height_m`` tall: every length in proportion, except
        the ``measured`` ones, which keep their metres (:meth:`with_lengths`)."""
        height_m = check_height(height_m)
        k = height_m / self.height_m
        segs = []
        for s in self.segments:
            segs.append(s.model_copy(update={
                "length": s.length * k,
                "offset": None if s.offset is None else tuple(c * k for c in s.offset),
            }))
        out = self.model_copy(update={"height_m": height_m, "root_height": self.root_height * k,
                                      "segments": tuple(segs), "measured": None})
        if self.measured:
            out = out.with_lengths({name: self.segment(name).length for name in self.measured})
        return out

    @property
    def lengths(self) -> dict[str, float]:
        """Segment → length (m), in model order."""
        return {s.name: s.length for s in self.segments}

    def with_lengths(self, lengths: Mapping[str, Any]) -> "BodyModel":
        """This model with the segment lengths ``lengths`` (segment → metres, each checked by
        :func:`check_lengths`) in place of its own; the other lengths stay as they are.

        What a length carries along: an explicit ``offset`` of a child (a shoulder on the
        torso) keeps its place relative to the parent's length along the parent's axis (the
        shoulder stays at the top of a longer torso; the part across the axis, e.g. the
        shoulder width, stays); a child without an offset hangs from the parent's distal end
        as always.  When the model has feet (segments named ``foot*``), ``root_height`` moves
        by the change of the lowest ankle below the root in the N-pose, so the feet stay on
        the floor.  The segments given are added to ``measured``; ``{}`` returns the model as
        it is.
        """
        lengths = check_lengths(self, lengths)
        if not lengths:
            return self
        old = self.lengths
        segs = []
        for s in self.segments:
            update: dict[str, Any] = {}
            if s.name in lengths:
                update["length"] = lengths[s.name]
            if s.offset is not None and s.parent in lengths:
                axis = np.asarray(self.segment(s.parent).axis, dtype=float)
                off = np.asarray(s.offset, dtype=float)
                along = float(off @ axis)
                off = off + along * (lengths[s.parent] / old[s.parent] - 1.0) * axis
                update["offset"] = tuple(float(c) for c in off)
            segs.append(s.model_copy(update=update) if update else s)
        measured = tuple(n for n in self.names if n in lengths or n in (self.measured or ()))
        out = self.model_copy(update={"segments": tuple(segs), "measured": measured})
        low_before, low_after = _lowest_ankle(self), _lowest_ankle(out)
        if low_before is not None and low_after is not None:
            root = max(0.0, self.root_height + low_before - low_after)
            out = out.model_copy(update={"root_height": root})
        return out

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json", exclude_none=True)


def check_height(height_m: Any) -> float:
    """``height_m`` as a float if it is a subject height this package scales to, else
    :class:`BodyModelError` (a ``ValueError``) saying why — the one check the runtime and the API use."""
    try:
        h = float(height_m)
    except (TypeError, ValueError):
        raise BodyModelError(f"height_m must be a number of metres, got {height_m!r}") from None
    if not math.isfinite(h) or not (MIN_HEIGHT_M <= h <= MAX_HEIGHT_M):
        raise BodyModelError(f"height_m must be between {MIN_HEIGHT_M} and {MAX_HEIGHT_M} m, got {height_m!r}")
    return h


def check_lengths(model: BodyModel, lengths: Any) -> dict[str, float]:
    """``lengths`` (segment → metres) as a dict of floats if every segment is one of ``model``'s
    and every length lies in ``MIN_LENGTH_M``–``MAX_LENGTH_M``, else :class:`BodyModelError`
    naming the first segment that is wrong."""
    if lengths is None:
        return {}
    if not isinstance(lengths, Mapping):
        raise BodyModelError(f"lengths must be a table of segment = metres, got {type(lengths).__name__}")
    if len(lengths) > MAX_LENGTHS:
        raise BodyModelError(f"lengths: at most {MAX_LENGTHS} segments, got {len(lengths)}")
    out: dict[str, float] = {}
    for name, value in lengths.items():
        if name not in model:
            shown = name[:64] if isinstance(name, str) else name
            raise BodyModelError(f"lengths.{shown}: {model.name!r} has no segment {shown!r} "
                                 f"(segments: {', '.join(model.names)})")
        if isinstance(value, bool):
            value = None
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise BodyModelError(f"lengths.{name} must be a number of metres, got {value!r}") from None
        if not math.isfinite(v) or not (MIN_LENGTH_M <= v <= MAX_LENGTH_M):
            raise BodyModelError(f"lengths.{name} must be between {MIN_LENGTH_M} and {MAX_LENGTH_M} m, got {value!r}")
        out[name] = v
    return out


def _lowest_ankle(model: BodyModel) -> float | None:
    """Height, relative to the root's proximal joint, of the lowest proximal joint of a ``foot*``
    segment in the N-pose (every segment frame aligned); ``None`` without feet."""
    pos: dict[str, np.ndarray] = {}
    for name in model.order:
        seg = model.segment(name)
        pos[name] = np.zeros(3) if seg.parent is None else pos[seg.parent] + model.offset_of(name)
    feet = [pos[n][2] for n in model.names if n.startswith("foot")]
    return float(min(feet)) if feet else None


def _line_of_segment(text: str | None, data: Any, index: int) -> int | None:
    """Best effort: the 1-based line where segments[index] is named in the source text."""
    if text is None or not isinstance(data, dict):
        return None
    segs = data.get("segments")
    if not isinstance(segs, list) or not (0 <= index < len(segs)) or not isinstance(segs[index], dict):
        return None
    name = segs[index].get("name")
    if not isinstance(name, str):
        return None
    # count earlier segments with the same name so duplicates map to the right line
    nth = sum(1 for s in segs[:index] if isinstance(s, dict) and s.get("name") == name)
    pattern = re.compile(r"""["']?name["']?\s*[:=]\s*["']""" + re.escape(name) + r"""["']""")
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if pattern.search(line)]
    return hits[nth] if nth < len(hits) else None


def _format_errors(err: ValidationError, source: str, text: str | None, data: Any) -> str:
    lines = []
    for e in err.errors():
        loc = list(e["loc"])
        ctx_err = (e.get("ctx") or {}).get("error")
        if isinstance(ctx_err, _TreeError):
            where = f"segments[{ctx_err.index}].parent" if "parent" in str(ctx_err) else f"segments[{ctx_err.index}]"
            line = _line_of_segment(text, data, ctx_err.index)
            msg = str(ctx_err).split(": ", 1)[1]
            name = ctx_err.name
            lines.append(f"{source}{f' line {line}' if line else ''}: {where} ({name!r}): {msg}")
            continue
        where = "".join(f"[{p}]" if isinstance(p, int) else (f".{p}" if i else str(p)) for i, p in enumerate(loc))
        line = None
        if len(loc) >= 2 and loc[0] == "segments" and isinstance(loc[1], int):
            line = _line_of_segment(text, data, loc[1])
        msg = e["msg"]
        if "input" in e and e["type"] not in ("missing",):
            msg += f" (got {e['input']!r})"
        lines.append(f"{source}{f' line {line}' if line else ''}: {where or 'model'}: {msg}")
    return "invalid body model: " + "; ".join(lines)


def model_from_dict(data: Any, *, source: str = "body model", text: str | None = None) -> BodyModel:
    """Validate a parsed body-model document; raises :class:`BodyModelError`."""
    if not isinstance(data, dict):
        raise BodyModelError(f"{source}: a body model is an object with name, height_m, root_height, segments; got {type(data).__name__}")
    try:
        return BodyModel.model_validate(data)
    except ValidationError as err:
        raise BodyModelError(_format_errors(err, source, text, data)) from None


def load_model(path: str | Path, height_m: float | None = None) -> BodyModel:
    """Load a body model from a ``.json`` or ``.toml`` file, scaled to ``height_m`` if given."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise BodyModelError(f"cannot read body model {str(path)!r}: {err.strerror or err}") from None
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except json.JSONDecodeError as err:
        raise BodyModelError(f"{path.name} line {err.lineno} column {err.colno}: not valid JSON: {err.msg}") from None
    except tomllib.TOMLDecodeError as err:
        raise BodyModelError(f"{path.name}: not valid TOML: {err}") from None
    model = model_from_dict(data, source=path.name, text=text)
    return model if height_m is None else model.scaled(height_m)


def load_preset(name: str, height_m: float = 1.75) -> BodyModel:
    """A preset body model (``full_body``, ``lower_body``, ``upper_body``, ``arm``) for a subject
    ``height_m`` tall; every length is proportional to ``height_m``."""
    if name not in PRESETS:
        raise BodyModelError(f"unknown body model preset {name!r}; choose one of {', '.join(PRESETS)}")
    height_m = check_height(height_m)
    return load_model(PRESET_DIR / f"{name}.json").scaled(height_m)
