"""Subject-specific segment lengths: the anthropometry file and the body model it gives.

An anthropometry file (TOML or JSON, docs/skeleton.md "Subject-specific segment lengths") names
a preset, the subject's height and measured segment lengths, for every suit (the top level) and
per suit (``[suits.NAME]`` tables)::

    preset = "full_body"
    height_m = 1.82

    [lengths]            # metres, proximal joint to distal end; the rest stay height-scaled
    thigh_l = 0.46
    thigh_r = 0.46

    [suits.lab-2]        # another subject on suit lab-2
    height_m = 1.64
    [suits.lab-2.lengths]
    shank_l = 0.39

Every key is optional.  In a ``[suits.NAME]`` table a missing ``preset`` or ``height_m`` is the
top level's; a missing ``lengths`` is the top level's when the preset is the same.  Wherever
``lengths`` is missing altogether, the lengths measured before (the suit's, the recording's)
stay while the preset stays; a ``lengths`` table, even empty, replaces them.

:func:`body_model` is the one rule that turns a preset, a height and measured lengths into a
:class:`~skeleton.model.BodyModel`.  Errors are :class:`~skeleton.model.BodyModelError` naming
the file and the key.  Like the rest of the package, this module never imports the server.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from skeleton.model import MAX_LENGTHS, PRESETS, BodyModel, BodyModelError, check_height, check_lengths, \
    load_preset

MAX_FILE_BYTES = 1 << 20  # an anthropometry file is a few lines; anything larger is refused
MAX_SUITS = 256
_KEYS = ("preset", "height_m", "lengths")


@dataclass(frozen=True)
class BodySpec:
    """What an anthropometry entry gives: each field ``None`` when the entry leaves it out."""

    preset: str | None = None
    height_m: float | None = None
    lengths: Mapping[str, float] | None = None  # None: not given (earlier measurements stay)


@dataclass(frozen=True)
class Anthropometry:
    """A parsed anthropometry file: the entry for every suit and the per-suit entries."""

    default: BodySpec = field(default_factory=BodySpec)
    suits: Mapping[str, BodySpec] = field(default_factory=dict)
    source: str = "anthropometry"

    def for_suit(self, suit: str | None) -> BodySpec:
        """The entry of ``suit``: its table over the top level (see the module docstring)."""
        own = self.suits.get(suit) if suit is not None else None
        if own is None:
            return self.default
        preset = own.preset or self.default.preset
        lengths = own.lengths
        if lengths is None and preset == self.default.preset:
            lengths = self.default.lengths
        return BodySpec(preset, own.height_m if own.height_m is not None else self.default.height_m, lengths)


def body_model(preset: str, height_m: float, lengths: Mapping[str, Any] | None = None) -> BodyModel:
    """The preset ``preset`` scaled to ``height_m`` with the measured ``lengths`` in place
    (:meth:`BodyModel.with_lengths`); :class:`BodyModelError` names what is wrong."""
    return load_preset(preset, height_m).with_lengths(lengths or {})


def resolve(spec: BodySpec, preset: str, height_m: float,
            lengths: Mapping[str, float] | None = None) -> BodyModel:
    """The body model of ``spec`` over a current one (``preset``, ``height_m``, measured
    ``lengths``): what ``spec`` leaves out stays, measured lengths only while the preset stays."""
    new_preset = spec.preset or preset
    new_lengths = spec.lengths
    if new_lengths is None:
        new_lengths = lengths if new_preset == preset else None
    return body_model(new_preset, spec.height_m if spec.height_m is not None else height_m, new_lengths)


def _entry(data: Any, where: str, source: str, *, top: bool) -> BodySpec:
    if not isinstance(data, dict):
        raise BodyModelError(f"{source}: {where or 'the file'} must be a table, got {type(data).__name__}")
    allowed = _KEYS + (("suits",) if top else ())
    for key in data:
        if key not in allowed:
            name = f"{where}.{key}" if where else key
            raise BodyModelError(f"{source}: unknown key {name!r} (known: {', '.join(allowed)})")
    prefix = f"{where}." if where else ""
    preset = data.get("preset")
    if preset is not None and preset not in PRESETS:
        raise BodyModelError(f"{source}: {prefix}preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    height = data.get("height_m")
    if height is not None:
        if isinstance(height, bool):
            raise BodyModelError(f"{source}: {prefix}height_m must be a number of metres, got {height!r}")
        try:
            height = check_height(height)
        except BodyModelError as err:
            raise BodyModelError(f"{source}: {prefix}{err}") from None
    lengths = data.get("lengths")
    if lengths is not None:
        if not isinstance(lengths, dict):
            raise BodyModelError(f"{source}: {prefix}lengths must be a table of segment = metres")
        if len(lengths) > MAX_LENGTHS:
            raise BodyModelError(f"{source}: {prefix}lengths: at most {MAX_LENGTHS} segments, got {len(lengths)}")
        lengths = dict(lengths)
    return BodySpec(preset, height, lengths)


def _check_entry(spec: BodySpec, preset: str, where: str, source: str) -> None:
    """Lengths of an entry against the preset they are for (the entry's, else ``preset``)."""
    if spec.lengths is None:
        return
    model = load_preset(spec.preset or preset)
    try:
        check_lengths(model, spec.lengths)
    except BodyModelError as err:
        raise BodyModelError(f"{source}: {where + '.' if where else ''}{err}") from None


def parse(data: Any, source: str = "anthropometry", *, preset: str = "full_body") -> Anthropometry:
    """Validate a parsed anthropometry document; lengths are checked against the entry's preset
    (``preset`` where the file names none).  :class:`BodyModelError` names the key."""
    default = _entry(data, "", source, top=True)
    _check_entry(default, preset, "", source)
    suits_data = data.get("suits") or {}
    if not isinstance(suits_data, dict):
        raise BodyModelError(f"{source}: suits must be a table of [suits.NAME] tables")
    if len(suits_data) > MAX_SUITS:
        raise BodyModelError(f"{source}: suits: at most {MAX_SUITS} suits, got {len(suits_data)}")
    suits: dict[str, BodySpec] = {}
    for name, entry in suits_data.items():
        where = f"suits.{name}"
        spec = _entry(entry, where, source, top=False)
        suits[name] = spec
        full = Anthropometry(default, {name: spec}).for_suit(name)
        _check_entry(full, preset, where, source)
    return Anthropometry(default, suits, source)


def load(path: str | Path, *, preset: str = "full_body") -> Anthropometry:
    """Read an anthropometry file (``.toml``, else JSON); see :func:`parse`."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            raw = f.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise BodyModelError(f"cannot read anthropometry file {str(path)!r}: {err.strerror or err}") from None
    if len(raw) > MAX_FILE_BYTES:
        raise BodyModelError(f"{path.name}: larger than {MAX_FILE_BYTES} bytes: not an anthropometry file")
    try:
        text = raw.decode("utf-8")
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except UnicodeDecodeError:
        raise BodyModelError(f"{path.name}: not UTF-8 text") from None
    except json.JSONDecodeError as err:
        raise BodyModelError(f"{path.name} line {err.lineno} column {err.colno}: not valid JSON: {err.msg}") from None
    except tomllib.TOMLDecodeError as err:
        raise BodyModelError(f"{path.name}: not valid TOML: {err}") from None
    return parse(data, path.name, preset=preset)
