"""The live runtime: every suit's segments, their filters, calibration and frames.

:class:`Runtime` implements :class:`server.interface.RuntimeView` and wires the parts, each
in its own module:

- zenoh callback threads run :class:`server.live.ingest.Ingest` (decode, validate, enqueue only);
- one **filter worker** (:class:`server.live.worker.FilterWorker`) drains the queue into one
  ``estimators.FilterBank`` holding every segment of every suit;
- one **frame thread** (:class:`server.live.ticker.FrameTicker`) ticks at ``frame_rate_hz`` and
  hands each frame to the zenoh publishers (:class:`server.live.publish.Publishers`), the
  recording sink and every frame listener (the API);
- :class:`server.live.calibration.LiveCalibration` calibrates suits on request and, with
  ``auto_calibrate``, after frame ticks; a calibration document sent to the queryable
  ``bodycap/<suit>/calibration`` (by ``bodycap replay``) is installed as it is, and answered;
- :class:`server.live.sync.Markers` records labelled ``marker`` events (the API's :meth:`Runtime.mark`)
  and :class:`server.live.sync.SyncInput` those a trigger device publishes on ``bodycap/<suit>/sync``
  (with ``lsl_markers``, also on a Lab Streaming Layer stream: :mod:`server.live.lsl`);
- :class:`server.live.magcal.MagCalStore` holds each segment's magnetometer calibration (bound
  to its node's clock id), which the filter worker applies, and the recent raw magnetometer
  rows to fit one from (:meth:`Runtime.fit_magcal`);
- :class:`server.live.registry.Registry` holds the suit and segment state they share;
- :class:`server.live.ownership.Ownership` (with a zenoh session) declares an owner token per
  suit this server fuses, stands by for suits another server owns, takes them over when their
  owner's token goes, and keeps the directory of servers and suits on the network.

Segment life: a segment appears on its node's liveliness PUT or first valid sample; it is
``missing`` until its first sample, ``uncalibrated`` or ``ok`` while fresh, ``stale`` when the
token vanishes or no sample came for ``stale_after_s``; it recovers when data returns (a node
restart — new clock id — resets its filter and clock estimate).

Every public method is safe from any thread and returns quickly.  This module must never
import ``api`` and never block a zenoh callback.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import estimators
from server.interface import FrameListener, UnknownSegment
from server.protocol import keys
from server.live.calibration import LiveCalibration
from server.live.config import LATENCY_BUCKETS_MS, NOMINAL_RATE_HZ, RuntimeConfig
from server.live.frames import LazySkeletonFrame
from server.live.ingest import Ingest, WorkQueue, undeclare_all
from server.live.magcal import MagCalRefused, MagCalStore, fit_recent, parse_document, parse_track
from server.live.ownership import Ownership, generated_server_id
from server.live.registry import Registry
from server.live.sink import NULL_SINK
from server.live.sync import Markers, SyncInput
from server.live.ticker import FrameTicker
from server.live.worker import FilterWorker
from server.schemas import CalibrationPose, CalibrationReport, Directory, SkeletonFrame, SuitStatus

if TYPE_CHECKING:
    import zenoh

    from server.interface import RecordingSink

log = logging.getLogger(__name__)


class Runtime:
    """The running server core (see the module docstring); start with :meth:`start`.

    ``session``: the zenoh session to subscribe and publish on (``None``: in-process only, items
    are fed to :meth:`process`); ``recorder``: where raw data, orientations, frames and events
    are recorded (``None``: nothing is); ``server_id`` this server's id (default: a new one);
    ``api_url`` where its HTTP API answers, advertised in the directory (may be set until
    :meth:`start`).
    """

    def __init__(self, session: zenoh.Session | None = None, config: RuntimeConfig | None = None, *,
                 recorder: RecordingSink | None = None, server_id: str | None = None,
                 api_url: str | None = None):
        self.config = config or RuntimeConfig()
        if self.config.frame_rate_hz <= 0:
            raise ValueError(f"frame rate must be positive, got {self.config.frame_rate_hz}")
        self.session = session
        sink = recorder if recorder is not None else NULL_SINK
        self.queue = WorkQueue(max_bytes=self.config.max_queue_bytes)
        self.ingest = Ingest(self.queue, suits=self.config.suits, config=self.config)
        self.bank = estimators.FilterBank(NOMINAL_RATE_HZ, 0, **self.config.filter_params)
        self.registry = Registry(self.config, self.bank, sink)
        self.registry.attach(self.ingest)
        self.magcal_store = MagCalStore(sink)
        self.worker = FilterWorker(self.config, self.queue, self.bank, self.registry, sink, self.magcal_store)
        self.ticker = FrameTicker(self.config, self.registry, sink)
        self.calibration = LiveCalibration(self.config, self.registry, sink)
        self.markers = Markers(self.registry, sink)
        self.sync = SyncInput(self.markers, self._clock_of, suits=self.config.suits)
        self.ownership = Ownership(server_id or generated_server_id(), self.config.suits, api_url,
                                   on_lost=self.registry.release)
        self.server_id = self.ownership.server_id
        self.lsl = None
        if self.config.lsl_markers:  # RuntimeError (saying why) when pylsl is missing
            from server.live.lsl import LslMarkers

            self.lsl = LslMarkers(self.server_id, self.config.max_suits)
            self.markers.outputs.append(self.lsl)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subscribers: list = []

    # -- life cycle -----------------------------------------------------------------------------
    def start(self) -> Runtime:
        """Declare the zenoh entities (when a session was given) and start both threads.

        Raises :class:`server.live.ownership.ServerIdTaken` when another server on the network
        runs with this server id (nothing is left declared then)."""
        if self.session is not None:
            self.ownership.start(self.session)
            self.registry.ownership = self.ownership
            from server.live.publish import Publishers

            self.ticker.publishers = Publishers(self.session, self, suits=self.config.suits)
            self.ingest.declare(self.session)
            self.sync.declare(self.session)
            self._subscribers.append(self.session.declare_queryable(
                keys.calibration_pattern(self.config.suits), self.on_calibration))
        tick = self.tick
        for target, name in ((lambda: self.worker.run(self._stop), "bodycap-filter"),
                             (lambda: self.ticker.run(self._stop, tick), "bodycap-frames")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop the threads and undeclare zenoh entities (the session itself is the caller's)."""
        self.ingest.undeclare()
        self.sync.undeclare()
        if self.lsl is not None:
            self.lsl.close()
        self.ownership.close()
        undeclare_all(self._subscribers)
        self._stop.set()
        self.queue.ready.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads.clear()
        publishers, self.ticker.publishers = self.ticker.publishers, None
        if publishers is not None:
            publishers.close()

    def on_calibration(self, query: zenoh.Query) -> None:
        """Zenoh queryable callback: install the calibration document ``{"calibration": …,
        "pose": …}`` of the query's payload; the reply says it was installed, or why not."""
        try:
            suit = keys.parse(str(query.key_expr))[0]
            doc = json.loads(query.payload.to_bytes() if query.payload is not None else b"null")
            self.calibration.install(suit, doc["calibration"], doc.get("pose"))
            log.info("suit %s: calibration installed from %s", suit, query.key_expr)
            query.reply(keys.calibration(suit), json.dumps({"installed": True}).encode())
        except Exception as err:  # never raise into zenoh
            log.warning("calibration on %s refused: %s", query.key_expr, err)
            try:
                query.reply_err(json.dumps({"error": f"calibration refused: {err}"}).encode())
            except Exception:  # the querier is gone
                pass

    def __enter__(self) -> Runtime:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the two threads' work, callable without them (tests, benchmarks) -----------------------
    def process(self, items: list) -> None:
        """Fuse a list of queued items (liveliness events and sample batches), in order."""
        self.worker.process(items)

    def tick(self, now_wall: float) -> list:
        """Assemble and publish one frame for every suit with news; returns the frames made."""
        now = time.monotonic()
        made = self.ticker.tick(now_wall)
        self.calibration.maybe_auto_calibrate(now)
        return made

    # -- RuntimeView ----------------------------------------------------------------------------
    def suits(self) -> list[SuitStatus]:
        return [self.suit(n) for n in self.registry.names()]

    def suit(self, suit: str) -> SuitStatus:
        status = self.registry.status(suit, self.ingest.counters.snapshot(), time.monotonic())
        status.server_id = self.server_id
        if self.magcal_store.active:
            for seg in status.segments:
                seg.magcal = self.magcal_store.state(suit, seg.name)
                seg.magcal_moved_ut = self.magcal_store.moved(suit, seg.name)
        return status

    def directory(self) -> Directory:
        return self.ownership.directory(self.registry.names())

    def latest_frame(self, suit: str) -> SkeletonFrame | None:
        with self.registry.lock:
            s = self.registry.require(suit)
            if isinstance(s.latest, LazySkeletonFrame):  # a plain, validated model for the API
                s.latest = s.latest.full()
            return s.latest

    def add_frame_listener(self, listener: FrameListener) -> Callable[[], None]:
        return self.ticker.add_listener(listener)

    def calibrate(self, suit: str, pose: CalibrationPose) -> CalibrationReport:
        return self.calibration.calibrate(suit, pose)

    def body(self, suit: str) -> tuple[str, float]:
        return self.registry.body(suit)

    def body_lengths(self, suit: str) -> tuple[dict[str, float], list[str]]:
        return self.registry.body_lengths(suit)

    def set_body(self, suit: str, preset: str, height_m: float, lengths: dict[str, float] | None = None) -> None:
        self.registry.set_body(suit, preset, height_m, lengths)

    def mark(self, suit: str, label: str, time_s: float | None = None) -> dict:
        return self.markers.mark(suit, label, time_s)

    def _magcal_target(self, suit: str, segment: str) -> int | None:
        """The filter instance of a segment of ``suit``'s body model (``None``: no samples yet)."""
        with self.registry.lock:
            s = self.registry.require(suit)
            if segment not in s.order:
                raise UnknownSegment(f"suit {suit} has no segment {segment!r}; its body model has "
                                     f"{', '.join(s.order)}")
            seg = s.segments.get(segment)
            return None if seg is None else seg.index

    def magcal(self, suit: str, segment: str) -> dict | None:
        self._magcal_target(suit, segment)
        return self.magcal_store.shown(suit, segment)

    def set_magcal(self, suit: str, segment: str, document: dict) -> dict:
        index = self._magcal_target(suit, segment)
        calibration, clock = parse_document(document)
        return self._install_magcal(suit, segment, calibration, clock, index, parse_track(document))

    def _install_magcal(self, suit: str, segment: str, calibration, clock: int | None, index: int | None,
                        track: bool = True) -> dict:
        live = self.ingest.clock_id(suit, segment)
        if clock is None:
            if live is None:
                raise MagCalRefused(f"no clock id: the node of {suit}/{segment} has sent no samples yet and "
                                    f"the document names none")
            clock = live
        elif live is not None and live != clock:
            raise MagCalRefused(f"the calibration was made for clock id {clock}, the node of {suit}/{segment} "
                                f"runs clock id {live} (it restarted, or another node took the segment): "
                                f"fit it again")
        calibration.clock_id = str(clock)
        calibration.node_id = calibration.node_id or f"{suit}/{segment}"
        self.magcal_store.install(suit, segment, calibration, clock, index, track)
        log.info("suit %s: magnetometer calibration of %s installed (clock id %d)", suit, segment, clock)
        return self.magcal_store.shown(suit, segment)

    def clear_magcal(self, suit: str, segment: str) -> bool:
        self._magcal_target(suit, segment)
        return self.magcal_store.remove(suit, segment)

    def fit_magcal(self, suit: str, segment: str, seconds: float) -> dict:
        index = self._magcal_target(suit, segment)
        clock = self.ingest.clock_id(suit, segment)
        calibration = fit_recent(self.magcal_store, index, clock, float(seconds), f"{suit}/{segment}")
        return self._install_magcal(suit, segment, calibration, clock, index)

    def _clock_of(self, suit: str, segment: str) -> tuple[int | None, object]:
        """``(clock id, clock aligner)`` of a segment's node (``None`` for what is not known)."""
        with self.registry.lock:
            s = self.registry.suits.get(suit) or self.registry.parked.get(suit)
            seg = None if s is None else s.segments.get(segment)
            aligner = None if seg is None else seg.aligner
        return self.ingest.clock_id(suit, segment), aligner

    def metrics(self) -> dict[str, float | dict[str, float]]:
        counters = self.ingest.counters
        flat: dict[str, float] = {}
        for (suit, seg), per in counters.snapshot().items():
            for reason, n in per.items():
                flat[f"node={suit}/{seg},reason={reason}"] = float(n)
        n_suits, n_segments = self.registry.counts()
        worker, ticker = self.worker, self.ticker
        hist = {}
        cumulative = 0
        for bound, count in zip(LATENCY_BUCKETS_MS, worker.latency_hist):
            cumulative += count
            hist[f"le={bound:g}"] = float(cumulative)
        hist["le=+Inf"] = float(worker.latency_count)
        return {
            "samples_in_total": float(counters.accepted_samples),
            "batches_in_total": float(counters.accepted_batches),
            "samples_fused_total": float(worker.samples_fused),
            "drops_total": flat,
            "filter_step_calls_total": float(worker.step_calls),
            "filter_step_seconds_total": float(worker.step_time_s),
            "frame_assembly_seconds_total": float(ticker.frame_time_s),
            "frames_out_total": float(ticker.frames_out),
            "frames_late_total": float(ticker.frames_late),
            "queue_length": float(len(self.queue)),
            "suits": float(n_suits),
            "segments": float(n_segments),
            "fuse_latency_ms_bucket": hist,
            "fuse_latency_ms_sum": float(worker.latency_sum_ms),
            "fuse_latency_ms_count": float(worker.latency_count),
            **self.registry.bounds_metrics(),
            "owned_suits": float(len(self.ownership.owned())),
            "standby_suits": float(len(self.ownership.standby())),
            "ownership_takeovers_total": float(self.ownership.takeovers),
            "ownership_yields_total": float(self.ownership.yielded),
            **self.sync.metrics(),
        }
