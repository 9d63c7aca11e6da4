"""Markers of a recorded session for the offline reports: the table rows and the lines on the plots.

A marker is a recorded event of kind ``"marker"`` whose data is ``{"label": str, "source":
"api" | "sync"}`` (``source`` says whether a user or an external trigger set it).  Its time is
the event's log time, on the same clock as the frames and the samples' times, so a marker is
placed on the time plots without conversion.  A marker whose label is not text is left out
and counted in the notes; labels are shortened to :data:`LABEL_MAX` characters and at most
:data:`MAX_MARKERS` markers are listed (the rest counted).
"""

from __future__ import annotations

import html
from typing import Any

KIND = "marker"
SOURCES = ("api", "sync")
LABEL_MAX = 120
MAX_MARKERS = 500
COLOUR = "black"


def session_markers(events: list[dict], t0: float | None) -> tuple[list[dict[str, Any]], list[float], list[str]]:
    """``(rows, absolute times, notes)`` of the marker events in ``events`` (``load.SessionData.events``).

    Rows: ``{"time_s", "label", "source"}``, times in seconds from ``t0`` (the first frame, or
    the first sample of a session without frames), in time order.
    """
    rows: list[tuple[float, str, str]] = []
    bad = 0
    for ev in events:
        if ev.get("kind") != KIND:
            continue
        data = ev.get("data")
        label = data.get("label") if isinstance(data, dict) else None
        t_ns = ev.get("log_time_ns")
        if not isinstance(label, str) or not isinstance(t_ns, int):
            bad += 1
            continue
        source = data.get("source")
        label = label if len(label) <= LABEL_MAX else label[:LABEL_MAX - 1] + "…"
        rows.append((t_ns / 1e9, label, source if source in SOURCES else "unknown"))
    rows.sort(key=lambda r: r[0])
    notes = []
    if bad:
        notes.append(f"{bad} marker event(s) without a text label left out")
    if len(rows) > MAX_MARKERS:
        notes.append(f"{len(rows)} markers: the first {MAX_MARKERS} listed")
        rows = rows[:MAX_MARKERS]
    base = t0 if t0 is not None else (rows[0][0] if rows else 0.0)
    out = [{"time_s": round(t - base, 4), "label": label, "source": source} for t, label, source in rows]
    return out, [r[0] for r in rows], notes


def html_table(rows: list[dict[str, Any]], caption: str = "") -> str:
    """The markers as an HTML table ("no markers" when there are none)."""
    if not rows:
        return f"<p>{html.escape(caption)}no markers recorded.</p>"
    body = "".join(f"<tr><td>{r['time_s']:.3f}</td><td style='text-align:left'>{html.escape(r['label'])}</td>"
                   f"<td>{html.escape(r['source'])}</td></tr>" for r in rows)
    return (f"<p>{html.escape(caption)}</p>" if caption else "") + (
        f"<table><tr><th>time (s)</th><th>label</th><th>source</th></tr>{body}</table>")


def draw(ax, times: list[float], rows: list[dict[str, Any]], t0: float) -> None:
    """Vertical lines at the markers' absolute ``times`` on a plot whose x axis is seconds from
    ``t0``, each with the label of its row (:func:`session_markers`) along it (one legend entry)."""
    for k, (t, label) in enumerate(zip(times, (r["label"] for r in rows))):
        ax.axvline(t - t0, color=COLOUR, lw=1.0, ls="--", label="marker" if k == 0 else None)
        ax.text(t - t0, 0.98, label, transform=ax.get_xaxis_transform(), rotation=90, fontsize=6,
                color=COLOUR, ha="right", va="top", clip_on=True)
