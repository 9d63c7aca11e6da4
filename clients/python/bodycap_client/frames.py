"""Typed skeleton frames: the JSON the server streams, with numpy arrays for the numbers.

Mirrors the server's frame schema (docs/api.md) without importing anything of the server.
This module must never do I/O.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SegmentPose:
    """One segment: orientation ``[w, x, y, z]`` (segment→earth, ENU), proximal joint position (m)."""

    orientation: np.ndarray
    position: np.ndarray
    status: str  # ok | stale | uncalibrated | missing


@dataclass(frozen=True)
class JointAngles:
    convention: str
    names: tuple[str, ...]
    degrees: np.ndarray


@dataclass(frozen=True)
class Frame:
    """One skeleton frame of one suit."""

    suit: str
    seq: int
    time: float
    segments: dict[str, SegmentPose]
    joints: dict[str, JointAngles] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, doc: dict) -> "Frame":
        try:
            segments = {
                name: SegmentPose(orientation=np.asarray(s["orientation"], dtype=float),
                                  position=np.asarray(s["position"], dtype=float), status=str(s["status"]))
                for name, s in doc["segments"].items()
            }
            joints = {
                name: JointAngles(convention=str(j["convention"]), names=tuple(j["names"]),
                                  degrees=np.asarray(j["degrees"], dtype=float))
                for name, j in (doc.get("joints") or {}).items()
            }
            return cls(suit=str(doc["suit"]), seq=int(doc["seq"]), time=float(doc["time"]),
                       segments=segments, joints=joints)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"not a bodycap skeleton frame: {exc!r}") from exc

    @classmethod
    def from_json(cls, text: str | bytes) -> "Frame":
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise ValueError(f"not a bodycap skeleton frame (invalid JSON): {exc}") from exc
        if not isinstance(doc, dict):
            raise ValueError("not a bodycap skeleton frame: expected a JSON object")
        return cls.from_dict(doc)

    @property
    def names(self) -> list[str]:
        """Segment names, in the order of :attr:`orientations` and :attr:`positions`."""
        return list(self.segments)

    @property
    def orientations(self) -> np.ndarray:
        """(n, 4) quaternions ``[w, x, y, z]`` in :attr:`names` order."""
        return np.array([s.orientation for s in self.segments.values()]).reshape(-1, 4)

    @property
    def positions(self) -> np.ndarray:
        """(n, 3) proximal joint positions (m) in :attr:`names` order."""
        return np.array([s.position for s in self.segments.values()]).reshape(-1, 3)

    def orientation(self, segment: str) -> np.ndarray:
        return self.segments[segment].orientation
