"""The body model of a recorded suit, from its session configuration (``bodycap.config``).

The one place that turns a suit's recorded configuration into a body model: the writer needs
each segment's parent (``/skeleton`` transforms), offline work needs the whole model.  A
configuration names its model by, in this order: ``body`` (a body-model document, as
``skeleton.model_from_dict`` reads it; JSON text is accepted), ``body_model`` (a preset name,
scaled to ``height_m``).  ``segment_parents`` (segment → parent), when given, is the tree the
writer uses.  A ``body`` document carries the measured segment lengths (``measured``; the
runtime also records them as ``body_lengths``), so a recording resolves to the skeleton it was
recorded with, and a different height rescales only the lengths that were not measured.

Offline commands may override the recording (``--body``): a preset name, or an anthropometry
file (``skeleton.anthropometry``; its top-level entry, or the ``[suits.NAME]`` table of the
recorded suit) over the recorded preset, height and measured lengths — what the override leaves
out stays, measured lengths only while the preset stays.  This module must never touch zenoh,
the API or the filters.
"""

from __future__ import annotations

from typing import Any, Mapping

from server.session.layout import json_or_text

_FALLBACK_PRESETS = ("arm", "lower_body", "upper_body", "full_body")
_PARENT_CACHE: dict[str, dict[str, str | None]] = {}


def recorded_model(config: Mapping[str, Any], height_m: float | None = None):
    """The body model the configuration names (``body``, else ``body_model``), ``None`` when it
    names none that loads.  ``height_m`` rescales it (default: the configuration's, 1.75 m)."""
    import skeleton

    body = config.get("body")
    if isinstance(body, str):
        body = json_or_text(body)
    if isinstance(body, dict):
        try:
            model = skeleton.model_from_dict(body)
            return model.scaled(height_m) if height_m else model
        except Exception:  # noqa: BLE001 — fall back to the preset name
            pass
    name = config.get("body_model")
    if isinstance(name, str):
        try:
            return skeleton.load_preset(name, height_m or _height(config))
        except Exception:  # noqa: BLE001 — an unknown preset: no model
            pass
    return None


def session_model(config: Mapping[str, Any], segments: list[str], preset: str | None = None,
                  height_m: float | None = None, suit: str | None = None):
    """The body model of a session: the recorded one (:func:`recorded_model`), else the first
    preset (arm, lower body, upper body, full body) that holds every recorded segment; with
    ``preset`` (a preset name or the path of an anthropometry file, see the module docstring)
    and/or ``height_m`` over it.  ``suit`` picks an anthropometry file's ``[suits.NAME]`` table
    (default: ``config['suit']`` when recorded)."""
    import skeleton

    if preset and str(preset) not in skeleton.PRESETS:
        return _override(config, segments, _anthropometry(preset, config, suit), height_m)
    if preset:
        from skeleton.anthropometry import BodySpec

        return _override(config, segments, BodySpec(preset=str(preset)), height_m)
    model = recorded_model(config, height_m)
    if model is not None:
        return model
    return _fallback(segments, height_m or _height(config))


def recorded_lengths(config: Mapping[str, Any]) -> dict[str, float]:
    """The measured segment lengths of a recording (``body_lengths``, else the ``body``
    document's ``measured`` segments); ``{}`` when none were measured."""
    given = config.get("body_lengths")
    if isinstance(given, str):
        given = json_or_text(given)
    if isinstance(given, dict):
        return {str(k): float(v) for k, v in given.items() if isinstance(v, (int, float))}
    body = config.get("body")
    if isinstance(body, str):
        body = json_or_text(body)
    if isinstance(body, dict) and isinstance(body.get("measured"), list):
        lengths = {s.get("name"): s.get("length") for s in body.get("segments", []) if isinstance(s, dict)}
        return {n: float(lengths[n]) for n in body["measured"] if isinstance(lengths.get(n), (int, float))}
    return {}


def _anthropometry(path, config: Mapping[str, Any], suit: str | None):
    from skeleton import anthropometry

    base = config.get("body_model") if isinstance(config.get("body_model"), str) else "full_body"
    found = anthropometry.load(path, preset=base if base in anthropometry.PRESETS else "full_body")
    name = suit or (config.get("suit") if isinstance(config.get("suit"), str) else None)
    return found.for_suit(name)


def _override(config: Mapping[str, Any], segments: list[str], spec, height_m: float | None):
    """``spec`` (a ``skeleton.anthropometry.BodySpec``) over the recorded body; ``height_m``, when
    given, over both."""
    import skeleton
    from skeleton import anthropometry

    recorded = config.get("body_model")
    if not (isinstance(recorded, str) and recorded in skeleton.PRESETS):
        recorded = spec.preset or _fallback(segments, 1.75).name
    height = height_m or spec.height_m or _height(config)
    return anthropometry.resolve(anthropometry.BodySpec(spec.preset, height, spec.lengths), recorded, height,
                                 recorded_lengths(config))


def _fallback(segments: list[str], height: float):
    import skeleton

    for name in _FALLBACK_PRESETS:
        model = skeleton.load_preset(name, height)
        if set(segments) <= set(model.names):
            return model
    return skeleton.load_preset("full_body", height)


def body_parents(config: Mapping[str, Any]) -> dict[str, str | None]:
    """Segment → parent: ``config['segment_parents']`` when given, else the tree of
    :func:`recorded_model`; ``{}`` when the configuration names no model (every segment then
    hangs from ``world``)."""
    given = config.get("segment_parents")
    if isinstance(given, str):
        given = json_or_text(given)
    if isinstance(given, dict):
        return dict(given)
    body = config.get("body")
    name = config.get("body_model")
    if body is None and isinstance(name, str):  # a preset: its tree does not depend on the height
        if name not in _PARENT_CACHE:
            _PARENT_CACHE[name] = _parents(recorded_model({"body_model": name}))
        return dict(_PARENT_CACHE[name])
    return _parents(recorded_model(config))


def _parents(model) -> dict[str, str | None]:
    return {} if model is None else {s.name: s.parent for s in model.segments}


def _height(config: Mapping[str, Any]) -> float:
    try:
        return float(config.get("height_m") or 1.75)
    except (TypeError, ValueError):
        return 1.75
