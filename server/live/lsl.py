"""Lab Streaming Layer output of markers (``bodycap serve --lsl``; needs ``pylsl``, extra ``lsl``).

Each suit's markers (``server.live.sync.Markers``: API, viewer and sync input) go out on one LSL
stream: name ``bodycap <suit> markers``, type ``Markers``, one string channel (the label),
irregular rate, source id ``bodycap/<server id>/<suit>`` (a recorder such as LabRecorder finds it
again after a restart).  A sample's LSL timestamp is the marker's server wall-clock time moved
into LSL's clock (``pylsl.local_clock``) by their difference at the time of the push, so a
marker placed in the past (an API ``time``, a node-clock sync time) keeps its place.  LSL's own
clock synchronisation then aligns it with the other LSL streams of the lab (EEG, EMG, force
plates).  Discovery follows LSL's configuration (``lsl_api.cfg``; by default multicast on the
local network).

The pushes come from the API's threads and zenoh callbacks: ``push_sample`` only queues the
sample in liblsl's buffer; an outlet is created on a suit's first marker (at most ``max_suits``).
"""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger(__name__)


def available() -> str | None:
    """``None`` when pylsl and its native liblsl load, else why not."""
    try:
        import pylsl

        pylsl.library_version()
    except Exception as err:  # ImportError, or the native library failing to load
        return f"the LSL output needs pylsl (pip install 'bodycap[lsl]'): {err}"
    return None


class LslMarkers:
    """A marker output (``server.live.sync.Markers.outputs``): one LSL string stream per suit."""

    def __init__(self, server_id: str, max_suits: int = 32):
        problem = available()
        if problem:
            raise RuntimeError(problem)
        import pylsl

        self._lsl = pylsl
        self.server_id = server_id
        self.max_suits = max_suits
        self._outlets: dict[str, object] = {}
        self._lock = threading.Lock()
        self.pushed = 0

    def _outlet(self, suit: str):
        with self._lock:
            outlet = self._outlets.get(suit)
            if outlet is None and len(self._outlets) < self.max_suits:
                lsl = self._lsl
                info = lsl.StreamInfo(f"bodycap {suit} markers", "Markers", 1, lsl.IRREGULAR_RATE, lsl.cf_string,
                                      f"bodycap/{self.server_id}/{suit}")
                channel = info.desc().append_child("channels").append_child("channel")
                channel.append_child_value("label", "label")
                channel.append_child_value("type", "Marker")
                info.desc().append_child_value("manufacturer", "bodycap")
                outlet = self._outlets[suit] = lsl.StreamOutlet(info)
            return outlet

    def __call__(self, suit: str, label: str, time_s: float) -> None:
        outlet = self._outlet(suit)
        if outlet is None:
            return
        stamp = self._lsl.local_clock() - (time.time() - time_s)
        outlet.push_sample([label], stamp)
        self.pushed += 1

    def close(self) -> None:
        with self._lock:
            self._outlets.clear()  # pylsl destroys an outlet with its last reference
