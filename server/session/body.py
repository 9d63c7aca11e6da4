"""The body model of a recorded suit, from its session configuration (``bodycap.config``).

The one place that turns a suit's recorded configuration into a body model: the writer needs
each segment's parent (``/skeleton`` transforms), offline work needs the whole model.  A
configuration names its model by, in this order: ``body`` (a body-model document, as
``skeleton.model_from_dict`` reads it; JSON text is accepted), ``body_model`` (a preset name,
scaled to ``height_m``).  ``segment_parents`` (segment → parent), when given, is the tree the
writer uses.  This module must never touch zenoh, the API or the filters.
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
                  height_m: float | None = None):
    """The body model of a session: ``preset`` if given, else the recorded one
    (:func:`recorded_model`), else the first preset (arm, lower body, upper body, full body)
    that holds every recorded segment."""
    import skeleton

    if preset:
        return skeleton.load_preset(preset, height_m or _height(config))
    model = recorded_model(config, height_m)
    if model is not None:
        return model
    height = height_m or _height(config)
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
