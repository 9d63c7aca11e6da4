"""Recorded magnetometer calibrations applied offline, with the live server's hard-iron tracking.

The configuration's ``magcal`` (segment → ``{"clock_id", "calibration", "track"}``, as the live
server kept it at the end of the recording) is applied to each segment's whole recording (the
clock id is not checked offline).  An entry that tracks (``"track"`` absent or true) has its
offset tracked as ``server.live.magcal`` tracks it live — ``estimators.magcal.track_step``, from
the fitted offset at the segment's first sample, each sample's node-time interval (one nominal
interval after a gap over ``TRACK_GAP_S``) — so a calibration installed before the node started
gives the live tracked offsets again.  The recorded ``track`` events are not replayed;
:func:`magcal_notes` compares them with the offline result for the reprocessing report.

Used by ``server.offline.reprocess``; reads no files, never imports ``server.live`` or ``api``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from server.session.load import SegmentData, SessionData


TRACK_GAP_S = 0.1
"""as live (``server.live.config.BRIDGE_FROM_S``): the sample after a longer node-time gap counts
one nominal interval in the hard-iron tracking."""


def mag_calibrated(segs: dict[str, SegmentData], entries: Any, rate_hz: float | None = None,
                   tracked: dict[str, dict] | None = None) -> dict[str, SegmentData]:
    """``segs`` with each recorded magnetometer calibration (``{segment: {"calibration": …,
    "track": bool}}``) applied to its segment's ``mag``; a malformed entry is skipped.  With
    ``rate_hz``, a tracking entry's offset is tracked over the samples (:func:`track_hard_iron`)
    and, given ``tracked``, its final state stored there per segment."""
    from dataclasses import replace

    from estimators.magcal import MagCalibration

    if not isinstance(entries, dict):
        return segs
    out = dict(segs)
    tracking = {}
    for name, entry in entries.items():
        if name not in out or not isinstance(entry, dict):
            continue
        try:
            cal = MagCalibration.from_dict(entry.get("calibration"))
        except (ValueError, TypeError, AttributeError):
            continue
        if rate_hz and entry.get("track") is not False:
            tracking[name] = cal
        else:
            out[name] = replace(out[name], mag=cal.apply(out[name].mag))
    if tracking:
        corrected, state = track_hard_iron({k: out[k] for k in tracking}, tracking, rate_hz)
        for name, mag in corrected.items():
            out[name] = replace(out[name], mag=mag)
        if tracked is not None:
            tracked.update(state)
    return out


def track_hard_iron(segs: dict[str, SegmentData], cals: dict, rate_hz: float) -> tuple[dict, dict]:
    """Each segment's magnetometer corrected by its calibration with the offset tracked sample after
    sample as the live server does (one ``track_step`` per sample index over every segment; the
    interval of a sample after a gap over ``TRACK_GAP_S`` is ``1 / rate_hz``, every interval at
    most ``TRACK_GAP_S``).  Returns ``({segment: corrected (n,3)}, {segment: {"offset_tracked_ut",
    "tracked_moved_ut", "tracked_updates"}})``."""
    from estimators.magcal import track_step

    names = list(segs)
    lengths = [len(segs[k].t_us) for k in names]
    steps = max(lengths)
    M = np.full((steps, len(names), 3), np.nan)
    D = np.zeros((steps, len(names)))
    for col, (name, n) in enumerate(zip(names, lengths)):
        dt = np.empty(n)
        dt[:1] = 1.0 / rate_hz
        dt[1:] = np.diff(segs[name].t_us) * 1e-6
        dt[dt > TRACK_GAP_S] = 1.0 / rate_hz
        M[:n, col], D[:n, col] = segs[name].mag, np.clip(dt, 0.0, TRACK_GAP_S)
    offset = np.stack([cals[k].offset for k in names]).astype(np.float64)
    W = np.stack([cals[k].matrix for k in names]).astype(np.float64)
    norm = np.array([cals[k].field_norm_ut for k in names], dtype=np.float64)
    C = np.empty_like(M)
    updates = np.zeros(len(names), dtype=np.int64)
    for j in range(steps):
        C[j], moved = track_step(offset, W, norm, M[j], D[j])
        updates += moved
    corrected = {name: C[:n, col].copy() for col, (name, n) in enumerate(zip(names, lengths))}
    state = {name: {"offset_tracked_ut": [float(v) for v in offset[col]],
                    "tracked_moved_ut": float(np.linalg.norm(offset[col] - cals[name].offset)),
                    "tracked_updates": int(updates[col])} for col, name in enumerate(names)}
    return corrected, state


def magcal_notes(data: SessionData, est) -> list[str]:
    """A line per segment of ``est.magcal_tracked`` (``server.offline.reprocess.Estimates``): its
    offset's movement offline and, if recorded, the last live record."""
    last = {}
    for e in data.events:
        d = e.get("data") if e.get("kind") == "magcal" else None
        if isinstance(d, dict) and d.get("action") == "track" and isinstance(d.get("tracked_moved_ut"), (int, float)):
            last[d.get("segment")] = d
    notes = []
    for name, state in sorted(est.magcal_tracked.items()):
        line = f"magnetometer calibration of {name}: offset tracked, moved {state['tracked_moved_ut']:.2f} µT"
        if name in last:
            live = np.array(last[name].get("offset_tracked_ut", [np.nan] * 3), dtype=float)
            gap = float(np.linalg.norm(live - np.array(state["offset_tracked_ut"])))
            line += (f" (last live record: moved {float(last[name]['tracked_moved_ut']):.2f} µT, "
                     f"{gap:.2f} µT from the offline end)")
        notes.append(line)
    return notes
