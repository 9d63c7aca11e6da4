"""The gait section of ``bodycap analyze``: foot contacts, temporal and spatial gait parameters,
gait-cycle-normalised joint angles, and the root translation that exports can carry.

Methods (``skeleton.gait``, ``skeleton.translation``; docs/skeleton.md): zero-velocity stance
detection on each foot's gyroscope gives initial contact and toe-off; the stance foot pinned to
the ground gives the pelvis path, whose displacement between contacts gives stride length and
walking speed.  Everything that cannot be computed is ``None`` with the reason in ``notes``.
Jumps (``skeleton.jumps``): flights from the pelvis accelerometer's free fall; heights from
flight time (the take-off-velocity height needs the sensor orientation, which this section does
not re-estimate, so it is left out and said so).
"""

from __future__ import annotations

import csv
import html
from pathlib import Path
from typing import Any

import numpy as np

from skeleton.gait import gait_parameters, normalised_cycles, stride_lengths
from skeleton.jumps import detect_jumps
from skeleton.translation import FEET, root_translation

CURVE_JOINTS = ("hip", "knee", "ankle")  # first (sagittal) angle of each, per side


def foot_gyr(data, series, foot: str) -> np.ndarray | None:
    """The foot's raw gyroscope on the grid ``series.t`` (NaN where its frames are not ok)."""
    seg = data.segments.get(foot)
    if seg is None or len(seg.time_s) < 2 or foot not in series.q:
        return None
    g = np.stack([np.interp(series.t, seg.time_s, seg.gyr[:, i]) for i in range(3)], axis=1)
    st = series.status.get(foot)
    if st is not None:
        g[np.asarray(st) != "ok"] = np.nan
    return g


def gait_section(data, series, angles: dict, angle_t: np.ndarray) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(json_section, plot_data)`` of a session: see the module docstring."""
    notes: list[str] = []
    out: dict[str, Any] = {"method": "zero-velocity stance detection on the foot gyroscopes; stance foot pinned",
                           "notes": notes, "jumps": jump_section(data)}  # without feet: every flight is a jump
    if series is None or not len(series.t):
        notes.append("no orientation series: no gait analysis")
        return out, {}
    model, t = series.model, series.t
    gyr = {f: foot_gyr(data, series, f) if f in model else None for f in FEET}
    q = {s: v for s, v in series.q.items()}
    tr = root_translation(model, t, q, gyr)
    out["translation"] = {"available": tr.available, "note": tr.note}
    if not all(f in model for f in FEET):
        notes.append("the body model has no feet: no gait analysis")
        return out, {"t": t, "root": tr.root}
    res = gait_parameters(t, gyr)
    notes += res.notes
    out["jumps"] = jump_section(data, res.events)
    feet: dict[str, Any] = {}
    for foot in FEET:
        ev = res.events.get(foot)
        row: dict[str, Any] = {"strides": int(max(0, ev.ic.size - 1)) if ev is not None else 0,
                               "stride_time_s": res.stride_time_s.get(foot),
                               "stance_pct": res.stance_pct.get(foot), "swing_pct": res.swing_pct.get(foot),
                               "stride_length_m": None, "speed_m_s": None}
        if ev is not None and tr.available and row["stride_time_s"]:
            lengths = stride_lengths(tr.root, t, ev.ic)
            lengths = lengths[np.isfinite(lengths)]
            if lengths.size:
                row["stride_length_m"] = float(np.median(lengths))
                row["speed_m_s"] = row["stride_length_m"] / row["stride_time_s"]
        elif not tr.available:
            notes.append(f"{foot}: no stride length or speed: {tr.note}")
        feet[foot] = row
    out["feet"] = feet
    out["cadence_spm"] = res.cadence_spm
    out["symmetry_index_pct"] = res.symmetry_index_pct
    out["events"] = {f: {"ic_s": [round(float(x - t[0]), 4) for x in ev.ic], "to_s": [round(float(x - t[0]), 4) for x in ev.to]}
                     for f, ev in res.events.items()}
    curves: dict[str, Any] = {}
    for foot, side in (("foot_l", "l"), ("foot_r", "r")):
        ev = res.events.get(foot)
        if ev is None or ev.ic.size < 2:
            continue
        for joint in CURVE_JOINTS:
            name = f"{joint}_{side}"
            if name not in angles:
                continue
            names, deg = angles[name]
            mean, sd, n = normalised_cycles(angle_t, deg[:, 0], ev.ic)
            if n:
                curves[name] = {"angle": names[0], "strides": n, "mean_deg": np.round(mean, 2).tolist(),
                                "sd_deg": np.round(sd, 2).tolist()}
    out["normalised_curves"] = curves
    if not curves:
        notes.append("no complete strides with joint angles: no normalised curves")
    return out, {"t": t, "root": tr.root, "events": res.events}


ONE_FOOT_S = 0.1  # a landing within this of one foot's initial contact and not of the other's: one foot


def _one_footed(landing_s: float, events: dict) -> bool:
    """Whether the gait detector saw exactly one foot land at ``landing_s`` (a running step)."""
    near = [ev is not None and ev.ic.size and bool(np.any(np.abs(ev.ic - landing_s) <= ONE_FOOT_S))
            for ev in (events.get(f) for f in FEET)]
    return sum(bool(n) for n in near) == 1


def jump_section(data, events: dict | None = None) -> dict[str, Any]:
    """Jumps of the session from the pelvis's raw accelerometer (times from its first sample).
    With the feet's gait ``events``, a flight that lands on one foot (an initial contact of one
    foot within ``ONE_FOOT_S`` of the landing, none of the other) is a running step, not a jump,
    and a flight landing within ``2 × ONE_FOOT_S`` of the end cannot be judged: both are left out
    and counted in the notes."""
    seg = data.segments.get("pelvis")
    res = detect_jumps(seg.time_s, seg.acc) if seg is not None and len(seg.time_s) > 2 else detect_jumps(np.zeros(0), None)
    t0 = float(seg.time_s[0]) if seg is not None and len(seg.time_s) else 0.0
    steps = [j for j in res.jumps if events and _one_footed(j.landing_s, events)]
    end = float(seg.time_s[-1]) if seg is not None and len(seg.time_s) else 0.0
    late = [j for j in res.jumps if events and j not in steps and j.landing_s > end - 2 * ONE_FOOT_S]
    res.jumps = [j for j in res.jumps if j not in steps and j not in late]
    if steps:
        res.notes.append(f"{len(steps)} flights landed on one foot (running steps): not counted as jumps")
    if late:
        res.notes.append(f"{len(late)} flight(s) landing at the end of the recording: the landing cannot be judged")
    rows = [{"takeoff_s": round(j.takeoff_s - t0, 4), "landing_s": round(j.landing_s - t0, 4), "flight_s": round(j.flight_s, 4),
             "height_flight_m": round(j.height_flight_m, 4), "contact_s": None if j.contact_s is None else round(j.contact_s, 4),
             "rsi": None if j.rsi is None else round(j.rsi, 3), "after_drop": j.after_drop} for j in res.jumps]
    drops = [f"drop from {d.drop_height_m:.2f} m (fall {d.fall_s:.3f} s, g·t²/2) at {d.takeoff_s - t0:.2f} s" for d in res.drops]
    return {"method": "free fall of the pelvis accelerometer; h = g·t²/8; drop jumps: contact time and RSI = h / contact", "jumps": rows,
            "notes": res.notes + drops + (["take-off velocity height not computed (needs the pelvis sensor orientation)"] if rows else [])}


def write_csv(section: dict[str, Any], out_dir: Path) -> list[Path]:
    """``gait.csv`` (one row per foot) and ``gait_curves.csv`` (0–100 % of the cycle)."""
    paths = []
    feet = section.get("feet") or {}
    if feet:
        p = out_dir / "gait.csv"
        keys = ["strides", "stride_time_s", "stance_pct", "swing_pct", "stride_length_m", "speed_m_s"]
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["foot"] + keys + ["cadence_spm"])
            for foot, row in feet.items():
                w.writerow([foot] + ["" if row[k] is None else row[k] for k in keys] + [section.get("cadence_spm") or ""])
        paths.append(p)
    curves = section.get("normalised_curves") or {}
    if curves:
        p = out_dir / "gait_curves.csv"
        with open(p, "w", newline="") as fh:
            w = csv.writer(fh)
            names = list(curves)
            w.writerow(["cycle_pct"] + [f"{n}_{k}" for n in names for k in ("mean_deg", "sd_deg")])
            for i in range(101):
                w.writerow([i] + [v for n in names for v in (curves[n]["mean_deg"][i], curves[n]["sd_deg"][i])])
        paths.append(p)
    jumps = (section.get("jumps") or {}).get("jumps") or []
    if jumps:
        p = out_dir / "jumps.csv"
        with open(p, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(jumps[0]))
            w.writeheader()
            w.writerows(jumps)
        paths.append(p)
    return paths


def html_section(section: dict[str, Any], plots: list[tuple[str, str]]) -> str:
    """The HTML of the gait section (``plots``: (title, base64 PNG))."""
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in section.get("notes", []))
    tr = section.get("translation") or {}
    rows = ""
    for foot, row in (section.get("feet") or {}).items():
        cells = "".join(f"<td>{'—' if v is None else (f'{v:.3f}' if isinstance(v, float) else v)}</td>" for v in row.values())
        rows += f"<tr><th>{html.escape(foot)}</th>{cells}</tr>"
    table = ""
    if rows:
        head = "".join(f"<th>{k}</th>" for k in next(iter(section["feet"].values())))
        table = f"<table><tr><th>foot</th>{head}</tr>{rows}</table>"
    cad = section.get("cadence_spm")
    sym = ", ".join(f"{k} {v:.1f} %" for k, v in (section.get("symmetry_index_pct") or {}).items() if v is not None) or "—"
    figs = "".join(f"<h3>{html.escape(t)}</h3><img alt='{html.escape(t)}' src='data:image/png;base64,{p}'>" for t, p in plots)
    jumps = section.get("jumps") or {}
    jrows = "".join("<tr>" + "".join(f"<td>{'—' if v is None else v}</td>" for v in j.values()) + "</tr>" for j in jumps.get("jumps", []))
    jtable = (f"<table><tr>{''.join(f'<th>{k}</th>' for k in jumps['jumps'][0])}</tr>{jrows}</table>" if jrows else "")
    jnotes = "".join(f"<li>{html.escape(n)}</li>" for n in jumps.get("notes", []))
    return (f"<h2>Gait</h2><p>{html.escape(section.get('method', ''))}. Root translation: "
            f"{html.escape(tr.get('note', '—'))}.</p><ul>{notes}</ul>{table}"
            f"<p>Cadence {'—' if cad is None else f'{cad:.1f} steps/min'} · symmetry index {sym}</p>{figs}"
            f"<h2>Jumps</h2><p>{html.escape(jumps.get('method', ''))}</p><ul>{jnotes}</ul>{jtable}")


def plots(a) -> list[tuple[str, str]]:
    """Normalised curves per side with SD bands, and the knee angles with the contacts drawn
    (``a``: a ``server.offline.analyze.Analysis``)."""
    import matplotlib.pyplot as plt

    from server.offline.figures import png
    from server.offline.markers import draw as marker_draw

    section, plot_data, angles = a.gait or {}, a._gait_plot or {}, a._angles or {}
    angle_t = a._t if a._t is not None else np.zeros(0)

    out = []
    curves = section.get("normalised_curves") or {}
    if curves:
        fig, axes = plt.subplots(1, len(CURVE_JOINTS), figsize=(13, 3.2))
        x = np.arange(101)
        for ax, joint in zip(np.atleast_1d(axes), CURVE_JOINTS):
            for side, colour in (("l", "tab:blue"), ("r", "tab:red")):
                c = curves.get(f"{joint}_{side}")
                if c is None:
                    continue
                m, s = np.array(c["mean_deg"]), np.array(c["sd_deg"])
                ax.plot(x, m, color=colour, label=f"{side} ({c['strides']} strides)")
                ax.fill_between(x, m - s, m + s, color=colour, alpha=0.2)
            ax.set_title(joint)
            ax.set_xlabel("% gait cycle")
            ax.set_ylabel("deg")
            ax.legend(fontsize=7)
        out.append(("gait-cycle-normalised angles (mean ± SD)", png(fig)))
    events = plot_data.get("events") or {}
    if events and len(angle_t):
        fig, ax = plt.subplots(figsize=(13, 3))
        t0 = plot_data["t"][0]
        for side, colour in (("l", "tab:blue"), ("r", "tab:red")):
            if f"knee_{side}" in angles:
                ax.plot(angle_t - t0, angles[f"knee_{side}"][1][:, 0], color=colour, lw=0.8, label=f"knee_{side}")
            ev = events.get(f"foot_{side}")
            if ev is not None:
                for x in ev.ic:
                    ax.axvline(x - t0, color=colour, lw=0.5, ls="-")
                for x in ev.to:
                    ax.axvline(x - t0, color=colour, lw=0.5, ls=":")
        marker_draw(ax, a._marker_t, a.markers, t0)
        ax.set_xlabel("s")
        ax.set_ylabel("deg")
        ax.set_title("knee flexion with initial contacts (solid) and toe-offs (dotted)"
                     + (", markers (dashed)" if a.markers else ""))
        ax.legend(fontsize=7)
        out.append(("gait events", png(fig)))
    return out
