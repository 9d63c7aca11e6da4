"""Live magnetometer calibration: per suit and segment an optional ``estimators.magcal``
calibration, applied to the magnetometer rows the filter worker fuses, and a small ring of
recent raw magnetometer rows per segment to fit one from.

A calibration is bound to the clock id of the node it was made for (``wire.Batch.clock_id``,
new at every node start).  :meth:`MagCalStore.correct` applies it only to rows whose batch
carries that clock id; rows of another clock id (the node restarted, or another node publishes
on the key) pass uncorrected and the calibration shows as ``stale`` in the segment's status
until it is installed again or removed.  Installing or removing a calibration restarts the
segment's filter (:meth:`MagCalStore.take_resets`, done by the worker before its next step): its
heading and magnetic reference were learned from samples corrected otherwise, and would
otherwise take minutes to follow (in simulation, tens of degrees of heading error 25 s after an
installation without the restart, below 1° with it).  A calibration is never carried over to another clock
id: a restarted node may have been remounted, and a soft-iron matrix of another sensor would
bend the field instead of straightening it.

While a calibration is applied, its hard-iron offset follows a slow drift (unless installed with
``"track": false``): each corrected row steps the segment's offset by
``estimators.magcal.track_step`` — the rule of ``HardIronTracker`` (time constant 60 s, samples
whose corrected norm is within 15 % of the fitted one, at most 1 µT/s) with the row's own
interval, at most ``TRACK_MAX_DT_S``; the rows of a drain are stepped rank after rank (one
numpy call per rank over every instance holding such a row).  The tracked offset starts at the
fitted one on every installation and again when rows of another clock id arrive; it stays with
the segment when the segment's filter instance changes.  :meth:`MagCalStore.shown` and
:meth:`MagCalStore.moved` show it; each time it has moved ``TRACK_RECORD_UT`` from its last
record, a ``magcal`` event with ``action: "track"`` records it, at most once a second of server
time per segment (``TRACK_RECORD_MIN_S``; the recorded configuration keeps the fitted calibration).

The ring keeps, per filter instance, every ``RING_STRIDE``-th finite magnetometer row (at
100 Hz: 25 rows/s) with its node time and clock id, ``RING_ROWS`` rows at most (60 s at
100 Hz; 20 bytes a row, 30 kB a segment).  :meth:`MagCalStore.fit` fits the rows of the
node's current clock id of the last ``seconds`` (≤ ``MAX_FIT_S``) of node time.

Everything the filter worker calls (:meth:`correct`, :meth:`ring_rows`, :meth:`record`,
:meth:`rebind`) works on whole arrays of rows; the worker gathers clock ids and node times
per batch only for the rows the rings keep (every fourth) and, while a calibration is
installed, for every row.  Installing or removing records a ``magcal`` event and the suit's ``magcal``
configuration (every segment's entry: the recorded configuration is merged per top-level key).

This module must never touch zenoh, the filter bank or ``api``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from estimators import magcal

if TYPE_CHECKING:
    from server.interface import RecordingSink

RING_STRIDE = 4
RING_ROWS = 1500
MAX_FIT_S = 60.0
TRACK_RECORD_UT = 0.5
"""a tracked offset that moved this far (µT) since its last record is recorded again."""
TRACK_RECORD_MIN_S = 1.0
"""and at most once in this many seconds of server time per segment (a node whose timestamps run
fast moves its offset fast too: this bounds what it can make the recording hold)."""
TRACK_MAX_DT_S = 0.1
"""a row's interval counts at most this much in the tracking step (the worker's dt after a bridged gap
is already one nominal interval)."""


class MagCalRefused(ValueError):
    """A calibration document or a fit that is refused; the message says why, nothing is stored."""


@dataclass
class Entry:
    calibration: magcal.MagCalibration
    clock_id: int
    index: int | None = None    # the filter instance it is bound to (None: not yet seen)
    stale: bool = False         # the last rows of its segment came from another clock id
    track: bool = True          # the hard-iron offset follows a slow drift (module docstring)
    tracked: np.ndarray | None = None  # the tracked offset while not bound to an instance (None: the fitted one)
    updates: int = 0            # samples that moved the tracked offset (while not bound)

    def document(self) -> dict[str, Any]:
        return {"clock_id": self.clock_id, "calibration": self.calibration.to_dict(), "track": self.track}


def parse_document(document: Any) -> tuple[magcal.MagCalibration, int | None]:
    """``{"clock_id": int | null, "calibration": MagCalibration.to_dict(), "track": bool}`` →
    (calibration, clock id); :class:`MagCalRefused` on anything else.  ``track`` (default true)
    is read by :func:`parse_track`."""
    if not isinstance(document, dict) or not isinstance(document.get("calibration"), dict):
        raise MagCalRefused('expected {"clock_id": ..., "calibration": {...}} (an entry of bodycap magcal\'s output)')
    parse_track(document)
    clock = document.get("clock_id", document["calibration"].get("clock_id"))
    if isinstance(clock, str) and clock.isdigit():
        clock = int(clock)
    if clock is not None and (isinstance(clock, bool) or not isinstance(clock, int) or not 0 <= clock < 2**32):
        raise MagCalRefused(f"clock_id must be an unsigned 32-bit integer or null, got {clock!r}")
    try:
        cal = magcal.MagCalibration.from_dict(document["calibration"])
    except (ValueError, TypeError) as exc:
        raise MagCalRefused(str(exc)) from None
    eig = np.linalg.eigvalsh(0.5 * (cal.matrix + cal.matrix.T))
    if not (np.allclose(cal.matrix, cal.matrix.T, atol=1e-6) and eig[0] > 0.5 and eig[-1] < 2.0):
        raise MagCalRefused("the matrix is not a soft-iron correction (symmetric, eigenvalues 0.5-2)")
    if not np.all(np.abs(cal.offset) < 1000.0):
        raise MagCalRefused("the hard-iron offset is beyond 1000 µT")
    lo, hi = magcal.FIELD_NORM_RANGE_UT
    if not lo <= cal.field_norm_ut <= hi:
        raise MagCalRefused(f"field norm {cal.field_norm_ut:.1f} µT is outside {lo:.0f}-{hi:.0f} µT")
    return cal, (None if clock is None else int(clock))


def parse_track(document: dict) -> bool:
    """The document's ``track`` switch (absent or null: on); :class:`MagCalRefused` if not a bool."""
    track = document.get("track")
    if track is None:
        return True
    if not isinstance(track, bool):
        raise MagCalRefused(f"track must be true or false, got {track!r}")
    return track


class MagCalStore:
    """The calibrations and rings of one runtime (module docstring); safe from any thread."""

    def __init__(self, sink: RecordingSink):
        self.sink = sink
        self.lock = threading.Lock()
        self.entries: dict[tuple[str, str], Entry] = {}
        self._unbound: set[tuple[str, str]] = set()
        # per filter instance: the applied correction (grown with the instances seen)
        self._on = np.zeros(0, dtype=bool)
        self._clock = np.zeros(0, dtype=np.int64)
        self._offset = np.zeros((0, 3))     # applied (tracked) offset
        self._matrix = np.zeros((0, 3, 3))
        self._stale = np.zeros(0, dtype=bool)
        # per filter instance: the hard-iron tracking (module docstring)
        self._track = np.zeros(0, dtype=bool)
        self._fitted = np.zeros((0, 3))     # the calibration's own offset
        self._norm = np.zeros(0)
        self._updates = np.zeros(0, dtype=np.int64)
        self._noted = np.zeros((0, 3))      # the tracked offset last recorded
        self._noted_at = np.zeros(0)        # and when (time.monotonic; −inf: never)
        # per filter instance: the ring of raw rows
        self._seen = np.zeros(0, dtype=np.int64)
        self._ring_mag = np.zeros((0, RING_ROWS, 3), dtype=np.float32)
        self._ring_t = np.zeros((0, RING_ROWS), dtype=np.int64)
        self._ring_clock = np.zeros((0, RING_ROWS), dtype=np.int64)
        self._owner: dict[int, tuple[str, str]] = {}
        self._resets: set[int] = set()  # instances whose filter restarts before their next step

    # -- the filter worker ---------------------------------------------------------------------
    def _grow(self, n: int) -> None:
        if n <= len(self._on):
            return
        extra = n - len(self._on)
        self._on = np.concatenate([self._on, np.zeros(extra, dtype=bool)])
        self._clock = np.concatenate([self._clock, np.full(extra, -1, dtype=np.int64)])
        self._offset = np.concatenate([self._offset, np.zeros((extra, 3))])
        self._matrix = np.concatenate([self._matrix, np.broadcast_to(np.eye(3), (extra, 3, 3))])
        self._stale = np.concatenate([self._stale, np.zeros(extra, dtype=bool)])
        self._track = np.concatenate([self._track, np.zeros(extra, dtype=bool)])
        self._fitted = np.concatenate([self._fitted, np.zeros((extra, 3))])
        self._norm = np.concatenate([self._norm, np.zeros(extra)])
        self._updates = np.concatenate([self._updates, np.zeros(extra, dtype=np.int64)])
        self._noted = np.concatenate([self._noted, np.zeros((extra, 3))])
        self._noted_at = np.concatenate([self._noted_at, np.full(extra, -np.inf)])
        self._seen = np.concatenate([self._seen, np.zeros(extra, dtype=np.int64)])
        self._ring_mag = np.concatenate([self._ring_mag, np.full((extra, RING_ROWS, 3), np.nan, dtype=np.float32)])
        self._ring_t = np.concatenate([self._ring_t, np.zeros((extra, RING_ROWS), dtype=np.int64)])
        self._ring_clock = np.concatenate([self._ring_clock, np.full((extra, RING_ROWS), -1, dtype=np.int64)])

    def bind_pending(self, keys_of_batches: list[tuple[str, str, int]]) -> None:
        """Bind waiting calibrations to their segment's filter instance: ``(suit, segment,
        instance)`` of the batches of a drain (the worker calls it only while one waits)."""
        with self.lock:
            for suit, segment, index in keys_of_batches:
                key = (suit, segment)
                if key in self._unbound:
                    self._bind(key, index)

    def _bind(self, key: tuple[str, str], index: int) -> None:
        entry = self.entries[key]
        self._grow(index + 1)
        entry.index = index
        self._on[index] = True
        self._clock[index] = entry.clock_id
        fitted = entry.calibration.offset
        self._offset[index] = fitted if entry.tracked is None else entry.tracked
        self._matrix[index] = entry.calibration.matrix
        self._stale[index] = False
        self._track[index] = entry.track
        self._fitted[index] = fitted
        self._norm[index] = entry.calibration.field_norm_ut
        self._updates[index] = entry.updates
        self._noted[index] = self._offset[index]
        self._noted_at[index] = -np.inf
        self._unbound.discard(key)
        self._resets.add(index)

    def _unbind(self, entry: Entry, reset: bool = False) -> None:
        if entry.index is not None and entry.index < len(self._on):
            entry.tracked = self._offset[entry.index].copy()  # kept for the segment's next instance
            entry.updates = int(self._updates[entry.index])
            self._on[entry.index] = False
            self._stale[entry.index] = False
            self._track[entry.index] = False
            if reset:
                self._resets.add(entry.index)
        entry.index = None

    def take_resets(self) -> list[int]:
        """Instances whose filter must restart before their next step (the worker resets them):
        a calibration was installed or removed, so their heading and magnetic reference were
        learned from samples corrected otherwise."""
        if not self._resets:
            return []
        with self.lock:
            out, self._resets = sorted(self._resets), set()
        return out

    @property
    def waiting(self) -> bool:
        """A calibration waits for its segment's first batch (see :meth:`bind_pending`)."""
        return bool(self._unbound)

    @property
    def active(self) -> bool:
        return bool(self.entries)

    def correct(self, inst: np.ndarray, clock: np.ndarray, mag: np.ndarray, rank: np.ndarray | None = None,
                dt: np.ndarray | None = None) -> np.ndarray:
        """``mag`` (rows of instances ``inst``, batches of clock ids ``clock``) with the
        calibration of each row's instance applied where its clock id matches (a new array).

        With ``rank`` (each row's position among its instance's rows, as :meth:`ring_rows`) and
        ``dt`` (each row's interval, s) the offsets of tracking calibrations follow the rows
        (``estimators.magcal.track_step``, one call per rank: every instance at most once in it);
        without them the offsets stay.  Rows of another clock id reset their instance's tracked
        offset to the fitted one."""
        notes = []
        with self.lock:
            n = len(self._on)
            if n == 0:
                return mag
            inside = inst < n
            on = np.zeros(len(inst), dtype=bool)
            on[inside] = self._on[inst[inside]]
            if not on.any():
                return mag
            rows = np.flatnonzero(on)
            idx = inst[rows]
            match = clock[rows] == self._clock[idx]
            if not match.all():
                other = idx[~match]
                self._stale[other] = True
                self._offset[other] = self._fitted[other]  # a clock-id change: tracking starts again
                self._noted[other] = self._fitted[other]
                self._updates[other] = 0
            self._stale[idx[match]] = False
            use, ui = rows[match], idx[match]
            out = mag.copy()
            if len(use):
                tracked = self._track[ui] if rank is not None and dt is not None else np.zeros(len(ui), dtype=bool)
                if not tracked.all():
                    fixed, fi = use[~tracked], ui[~tracked]
                    out[fixed] = np.einsum("nij,nj->ni", self._matrix[fi], mag[fixed] - self._offset[fi])
                if tracked.any():
                    self._track_rows(use[tracked], ui[tracked], rank, dt, mag, out)
                    notes = self._due_notes(np.unique(ui[tracked]))
        for suit, segment, data in notes:
            self.sink.event(suit, "magcal", {"segment": segment, "action": "track", **data})
        return out

    def _track_rows(self, rows: np.ndarray, idx: np.ndarray, rank: np.ndarray, dt: np.ndarray,
                    mag: np.ndarray, out: np.ndarray) -> None:
        """Correct ``rows`` (of instances ``idx``) into ``out`` while stepping their trackers, rank
        after rank (the lock held)."""
        if not rank[rows].any():  # one row per instance (one-sample payloads): one step
            offset = self._offset[idx]
            out[rows], moved = magcal.track_step(offset, self._matrix[idx], self._norm[idx], mag[rows],
                                                 np.clip(dt[rows], 0.0, TRACK_MAX_DT_S))
            self._offset[idx] = offset
            self._updates[idx] += moved
            return
        units, local = np.unique(idx, return_inverse=True)
        order = np.lexsort((local, rank[rows]))  # by rank, then instance: each rank's rows in instance order
        rows, local = rows[order], local[order]
        step_dt = np.clip(dt[rows], 0.0, TRACK_MAX_DT_S)
        m = mag[rows]
        offset, matrix, norm = self._offset[units], self._matrix[units], self._norm[units]
        corrected = np.empty((len(rows), 3))
        moved = np.zeros(len(rows), dtype=bool)
        cuts = np.flatnonzero(np.diff(rank[rows])) + 1
        u = len(units)
        for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(rows)]):
            if b - a == u:  # every instance in this rank (the usual case): the local arrays as they are
                corrected[a:b], moved[a:b] = magcal.track_step(offset, matrix, norm, m[a:b], step_dt[a:b])
            else:
                sel = local[a:b]
                o = offset[sel]
                corrected[a:b], moved[a:b] = magcal.track_step(o, matrix[sel], norm[sel], m[a:b], step_dt[a:b])
                offset[sel] = o
        out[rows] = corrected
        self._offset[units] = offset
        self._updates[units] += np.bincount(local, weights=moved, minlength=u).astype(np.int64)

    def _due_notes(self, idx: np.ndarray) -> list[tuple[str, str, dict]]:
        """Tracked offsets of instances ``idx`` that moved ``TRACK_RECORD_UT`` since their last
        record: ``(suit, segment, event data)`` to record (the lock held)."""
        now = time.monotonic()
        far = ((np.linalg.norm(self._offset[idx] - self._noted[idx], axis=1) >= TRACK_RECORD_UT)
               & (now - self._noted_at[idx] >= TRACK_RECORD_MIN_S))
        if not far.any():
            return []
        due = set(idx[far].tolist())
        notes = []
        for (suit, segment), entry in self.entries.items():
            if entry.index in due:
                i = entry.index
                self._noted[i] = self._offset[i]
                self._noted_at[i] = now
                notes.append((suit, segment, {"clock_id": entry.clock_id, **self._tracking(i)}))
        return notes

    def _tracking(self, index: int) -> dict[str, Any]:
        offset = self._offset[index]
        return {"offset_tracked_ut": [float(v) for v in offset],
                "tracked_moved_ut": float(np.linalg.norm(offset - self._fitted[index])),
                "tracked_updates": int(self._updates[index])}

    def ring_rows(self, inst: np.ndarray, rank: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which rows of a step go to the rings: ``(row indices, their sample counts)`` — every
        ``RING_STRIDE``-th sample of each instance; ``rank`` is each row's position among its
        instance's rows of this step (0, 1, …).  Counts every row."""
        with self.lock:
            top = int(inst.max()) + 1 if len(inst) else 0
            if top > len(self._seen):
                self._grow(top)
            k = self._seen[inst] + rank
            self._seen += np.bincount(inst, minlength=len(self._seen))
        rows = np.flatnonzero(k % RING_STRIDE == 0)
        return rows, k[rows]

    def record(self, inst: np.ndarray, k: np.ndarray, t_us: np.ndarray, clock: np.ndarray,
               mag: np.ndarray) -> None:
        """Keep the finite raw rows chosen by :meth:`ring_rows` (their instances, sample counts,
        node times, clock ids and values) in their instances' rings."""
        finite = np.isfinite(mag).all(axis=1)
        if not finite.any():
            return
        i = inst[finite]
        pos = (k[finite] // RING_STRIDE) % RING_ROWS
        with self.lock:
            self._ring_mag[i, pos] = mag[finite]
            self._ring_t[i, pos] = t_us[finite]
            self._ring_clock[i, pos] = clock[finite]

    def rebind(self, owners: dict[int, tuple[str, str]]) -> None:
        """After the registry's sweep: ``owners`` maps each filter instance to the segment now
        holding it.  A ring or calibration whose instance went to another segment (or none) is
        dropped from that instance; the calibration waits for its segment again."""
        with self.lock:
            for index, key in list(self._owner.items()):
                if owners.get(index) != key and index < len(self._seen):
                    self._seen[index] = 0
                    self._ring_clock[index] = -1
            self._owner = dict(owners)
            for key, entry in self.entries.items():
                if entry.index is not None and owners.get(entry.index) != key:
                    self._unbind(entry)
                    self._unbound.add(key)

    # -- API threads ---------------------------------------------------------------------------
    def install(self, suit: str, segment: str, calibration: magcal.MagCalibration, clock_id: int,
                index: int | None, track: bool = True) -> Entry:
        """Install (replacing any) and record it; ``index``: the segment's instance, if it has one;
        ``track``: the offset follows a slow drift (starting from the fitted one)."""
        entry = Entry(calibration, int(clock_id), track=bool(track))
        with self.lock:
            old = self.entries.get((suit, segment))
            if old is not None:
                self._unbind(old)
            self.entries[(suit, segment)] = entry
            self._unbound.add((suit, segment))
            if index is not None:
                self._bind((suit, segment), index)
                self._owner.setdefault(index, (suit, segment))
        self._record(suit, segment, "install", entry.document())
        return entry

    def remove(self, suit: str, segment: str) -> bool:
        with self.lock:
            entry = self.entries.pop((suit, segment), None)
            if entry is None:
                return False
            self._unbind(entry, reset=True)
            self._unbound.discard((suit, segment))
        self._record(suit, segment, "remove", None)
        return True

    def _record(self, suit: str, segment: str, action: str, document: dict | None) -> None:
        self.sink.event(suit, "magcal", {"segment": segment, "action": action, **(document or {})})
        self.sink.set_config(suit, {"magcal": self.documents(suit)})

    def documents(self, suit: str) -> dict[str, dict]:
        """Every segment's entry of ``suit``: ``{segment: {"clock_id", "calibration"}}``."""
        with self.lock:
            return {seg: e.document() for (s, seg), e in sorted(self.entries.items()) if s == suit}

    def state(self, suit: str, segment: str) -> str | None:
        """``applied`` / ``stale`` / ``None`` (no calibration) of a segment."""
        with self.lock:
            entry = self.entries.get((suit, segment))
            if entry is None:
                return None
            if entry.index is not None and entry.index < len(self._stale) and self._stale[entry.index]:
                return "stale"
            return "applied"

    def shown(self, suit: str, segment: str) -> dict | None:
        """The entry with its state and its tracked offset (``GET``), ``None`` without a calibration."""
        state = self.state(suit, segment)
        with self.lock:
            entry = self.entries.get((suit, segment))
            if entry is None:
                return None
            return {"segment": segment, "state": state, **entry.document(), **self._entry_tracking(entry)}

    def moved(self, suit: str, segment: str) -> float | None:
        """How far (µT) the segment's tracked offset is from the fitted one (``None``: no
        calibration, or one that does not track)."""
        with self.lock:
            entry = self.entries.get((suit, segment))
            if entry is None or not entry.track:
                return None
            return self._entry_tracking(entry)["tracked_moved_ut"]

    def _entry_tracking(self, entry: Entry) -> dict[str, Any]:
        if entry.index is not None and entry.index < len(self._on) and self._on[entry.index]:
            return self._tracking(entry.index)
        offset = entry.calibration.offset if entry.tracked is None else entry.tracked
        return {"offset_tracked_ut": [float(v) for v in offset],
                "tracked_moved_ut": float(np.linalg.norm(offset - entry.calibration.offset)),
                "tracked_updates": entry.updates}

    def recent(self, index: int, clock_id: int, seconds: float) -> np.ndarray:
        """The ring's rows of ``clock_id`` within the last ``seconds`` of node time (float64)."""
        with self.lock:
            if index >= len(self._seen):
                return np.zeros((0, 3))
            ok = self._ring_clock[index] == clock_id
            if not ok.any():
                return np.zeros((0, 3))
            t = self._ring_t[index]
            ok &= t >= t[ok].max() - int(seconds * 1e6)
            return self._ring_mag[index][ok].astype(np.float64)


def fit_recent(store: MagCalStore, index: int | None, clock_id: int | None, seconds: float,
               node_id: str) -> magcal.MagCalibration:
    """Fit the last ``seconds`` of a segment's ring; :class:`MagCalRefused` with the reason."""
    if not 0 < seconds <= MAX_FIT_S:
        raise MagCalRefused(f"seconds must be in (0, {MAX_FIT_S:g}], got {seconds:g}")
    if index is None or clock_id is None:
        raise MagCalRefused(f"segment {node_id} has sent no samples yet: start its node and turn it")
    rows = store.recent(index, clock_id, seconds)
    try:
        return magcal.fit(rows, node_id=node_id, clock_id=str(clock_id))
    except magcal.MagCalibrationError as exc:
        raise MagCalRefused(str(exc)) from None
