"""The recording sink the runtime writes to when no recorder is attached: it drops everything.

The runtime always holds a sink (:class:`server.interface.RecordingSink`): the recorder
(``server.session.recorder.Recorder``) when recording, else :data:`NULL_SINK`, so the worker,
the frame thread and calibration call it unconditionally.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class NullSink:
    """A :class:`server.interface.RecordingSink` that records nothing."""

    def raw(self, suit: str, segment: str, payload: bytes, batch: Any, recv_time_ns: int) -> None:
        pass

    def orientations(self, suit: str, time_s: float, orientations: Mapping[str, Any]) -> None:
        pass

    def frame(self, frame: Any, json_bytes: bytes | None = None) -> None:
        pass

    def event(self, suit: str, kind: str, data: Mapping[str, Any] | None = None,
              time_ns: int | None = None) -> None:
        pass

    def set_config(self, suit: str, config: Mapping[str, Any]) -> None:
        pass


NULL_SINK = NullSink()
