"""Sessions side by side: the analyses of two or more session files compared item by item.

Typical use: pre/post intervention, left vs right, two athletes.  Each session is analysed by
:func:`server.offline.analyze.summary` (the JSON of the single analysis, cached per file
version); the comparison is made from those results alone:

- **curves**: the gait-cycle-normalised angles (mean ± SD per side) of every session overlaid
  per joint and side; per later session the RMS and the mean of its mean curve minus the first
  session's;
- **ROM**: range of motion per joint angle, one column per session;
- **gait**: per foot strides, stride time, stance/swing %, stride length, speed; cadence and
  symmetry indices, one column per session;
- **markers**: each session's markers (``server.offline.markers``).

Differences are to the first session (``B − A``), and in percent of the first session's value
(``(B − A) / |A|``) where that makes sense (times, lengths, speeds, cadence, ranges of motion
of at least :data:`PCT_MIN_DEG` degrees; not for percentages, counts or symmetry indices).  A
session that cannot be compared on an item (no such joint in its body model, another angle
convention, no feet, no walking) has no value there and the item says why, from that session's
own analysis notes; nothing is filled in.  At most :data:`MAX_SESSIONS` sessions.

Each session's label is ``subject / trial`` from its recorded labels, else its session id (the
file stem), unless labels are given; labels are made unique.  :func:`compare_summaries` gives the
JSON (``GET /api/v1/sessions/compare``), :func:`write_report` writes ``comparison.html`` (PNG
plots embedded) with ``comparison.json``, ``comparison_rom.csv``, ``comparison_gait.csv`` and
``comparison_curves.csv``.  Never modifies a session file; never imports the API.
"""

from __future__ import annotations

import csv
import html
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from server.interface import InvalidComparison
from server.schemas import COMPARE_LABEL_MAX as LABEL_MAX, COMPARE_MAX_SESSIONS as MAX_SESSIONS

PCT_MIN_DEG = 1.0           # ROM below this: no percent difference (a near-zero base)
CURVE_JOINTS = ("hip", "knee", "ankle")
SIDES = (("l", "foot_l"), ("r", "foot_r"))
FOOT_PARAMETERS = (  # (key, unit, percent difference makes sense)
    ("strides", "", False), ("stride_time_s", "s", True), ("stance_pct", "%", False),
    ("swing_pct", "%", False), ("stride_length_m", "m", True), ("speed_m_s", "m/s", True))
COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray")


class CompareError(InvalidComparison):
    """The sessions or labels given cannot be compared (the message says why)."""


# ------------------------------------------------------------------------------------------
# Labels and checks
# ------------------------------------------------------------------------------------------

def check_count(n: int) -> None:
    """:class:`CompareError` unless 2 ≤ ``n`` ≤ :data:`MAX_SESSIONS`."""
    if n < 2:
        raise CompareError(f"a comparison needs at least 2 sessions, got {n}")
    if n > MAX_SESSIONS:
        raise CompareError(f"at most {MAX_SESSIONS} sessions can be compared at once, got {n}")


def parse_labels(text: str | None, n: int) -> list[str] | None:
    """``"pre,post"`` → ``["pre", "post"]`` for ``n`` sessions (None for no text); checked."""
    if text is None:
        return None
    return check_labels([x.strip() for x in text.split(",")], n)


def session_label(summary: dict[str, Any]) -> str:
    """``subject / trial`` from the recorded labels (either alone if only one is set), else the
    session id."""
    labels = summary.get("labels") or {}
    parts = [str(labels[k]).strip() for k in ("subject", "trial") if str(labels.get(k) or "").strip()]
    text = " / ".join(parts) or str(summary.get("session") or "session")
    return text if len(text) <= LABEL_MAX else text[:LABEL_MAX - 1] + "…"


def check_labels(given: Sequence[str], n: int) -> list[str]:
    """``given`` as the labels of ``n`` sessions: :class:`CompareError` unless one per session,
    none empty, none over :data:`LABEL_MAX` characters, no two alike."""
    given = [str(g) for g in given]
    if len(given) != n:
        raise CompareError(f"{len(given)} label(s) given for {n} sessions: give one per session")
    for g in given:
        if not g.strip():
            raise CompareError("a label is empty")
        if len(g) > LABEL_MAX:
            raise CompareError(f"a label is longer than {LABEL_MAX} characters")
    if len(set(given)) != len(given):
        raise CompareError(f"the labels repeat ({', '.join(given)}): give each session its own")
    return given


def _labels(summaries: Sequence[dict], given: Sequence[str] | None) -> list[str]:
    if given is not None:
        return check_labels(given, len(summaries))
    out: list[str] = []
    for s in summaries:
        base = label = session_label(s)
        k = 2
        while label in out:
            label, k = f"{base} ({k})", k + 1
        out.append(label)
    return out


# ------------------------------------------------------------------------------------------
# Item by item
# ------------------------------------------------------------------------------------------

def _row(item: dict[str, Any], values: list, reasons: list, pct: bool, *, comparable: list | None = None) -> dict:
    """``item`` with the values, the differences to the first and (``pct``) the percentages."""
    base = values[0]
    diffs, pcts = [None], [None]
    for k, v in enumerate(values[1:], start=1):
        ok = v is not None and base is not None and (comparable is None or comparable[k])
        diffs.append(float(v - base) if ok else None)
        pcts.append(float(100.0 * (v - base) / abs(base)) if ok and pct and abs(base) > 1e-12 else None)
    return {**item, "values": values, "difference": diffs, "difference_pct": pcts, "reasons": reasons}


def _no_joints_reason(summary: dict) -> str:
    for n in summary.get("notes") or []:
        if n.startswith("no joint statistics"):
            return n
    return "no joint statistics in this session"


def rom_rows(summaries: Sequence[dict]) -> list[dict[str, Any]]:
    """Range of motion per (joint, angle) of any session: see the module doc."""
    keys: list[tuple[str, str]] = []
    stats: list[dict[tuple[str, str], dict]] = []
    for s in summaries:
        mine = {(j["joint"], j["angle"]): j for j in s.get("joints") or []}
        stats.append(mine)
        keys += [k for k in mine if k not in keys]
    first_conv = summaries[0].get("conventions") or {}
    rows = []
    for joint, angle in keys:
        values, reasons, comparable = [], [], []
        for s, mine in zip(summaries, stats):
            j = mine.get((joint, angle))
            conv = (s.get("conventions") or {}).get(joint)
            values.append(float(j["range_of_motion_deg"]) if j else None)
            same = j is not None and (joint not in first_conv or conv == first_conv.get(joint))
            comparable.append(same)
            if j is not None and not same:
                reasons.append(f"angle convention {conv!r}, not {first_conv.get(joint)!r} as in the first session: "
                               "not compared")
            elif j is not None:
                reasons.append(None)
            elif not s.get("joints"):
                reasons.append(_no_joints_reason(s))
            elif joint not in (s.get("conventions") or {}):
                reasons.append(f"no joint {joint} in its body model ({s.get('body_model') or 'unknown'})")
            else:
                reasons.append(f"{joint} {angle}: fewer than 2 frames with both segments ok")
        base = values[0]
        row = _row({"joint": joint, "angle": angle, "unit": "deg"}, values, reasons,
                   base is not None and base >= PCT_MIN_DEG, comparable=comparable)
        rows.append(row)
    return rows


def _gait_reason(summary: dict, foot: str | None) -> str:
    """Why ``summary``'s gait has no value for ``foot`` (None: a whole-body item), from its notes."""
    gait = summary.get("gait")
    if not gait:
        return "no gait analysis in this session"
    others = [f for _, f in SIDES if f != foot]
    notes = [n for n in gait.get("notes") or [] if not any(n.startswith(o) for o in others)]
    return "; ".join(notes) or "not computed"


def gait_rows(summaries: Sequence[dict]) -> list[dict[str, Any]]:
    """Per foot parameters, cadence and symmetry indices: see the module doc."""
    rows = []
    for _, foot in SIDES:
        for key, unit, pct in FOOT_PARAMETERS:
            values, reasons = [], []
            for s in summaries:
                row = ((s.get("gait") or {}).get("feet") or {}).get(foot) or {}
                v = row.get(key)
                values.append(None if v is None else float(v))
                reasons.append(None if v is not None else _gait_reason(s, foot))
            rows.append(_row({"item": f"{foot} {key}", "foot": foot, "parameter": key, "unit": unit}, values, reasons, pct))
    values, reasons = [], []
    for s in summaries:
        v = (s.get("gait") or {}).get("cadence_spm")
        values.append(None if v is None else float(v))
        reasons.append(None if v is not None else _gait_reason(s, None))
    rows.append(_row({"item": "cadence_spm", "foot": None, "parameter": "cadence_spm", "unit": "steps/min"},
                     values, reasons, True))
    for key in ("stride_time", "stance"):
        values, reasons = [], []
        for s in summaries:
            v = ((s.get("gait") or {}).get("symmetry_index_pct") or {}).get(key)
            values.append(None if v is None else float(v))
            reasons.append(None if v is not None else _gait_reason(s, None))
        rows.append(_row({"item": f"symmetry_index_{key}_pct", "foot": None, "parameter": f"symmetry_index_{key}",
                          "unit": "%"}, values, reasons, False))
    return rows


def curve_items(summaries: Sequence[dict]) -> dict[str, dict[str, Any]]:
    """Per ``<joint>_<side>``: each session's normalised curve (or why not) and the differences
    of the mean curves to the first session's (RMS and mean over the cycle, degrees)."""
    out = {}
    for side, foot in SIDES:
        for joint in CURVE_JOINTS:
            name = f"{joint}_{side}"
            curves, reasons = [], []
            for s in summaries:
                c = ((s.get("gait") or {}).get("normalised_curves") or {}).get(name)
                curves.append(c)
                if c is not None:
                    reasons.append(None)
                elif name not in ((s.get("conventions") or {})) and s.get("conventions"):
                    reasons.append(f"no joint {name} in its body model ({s.get('body_model') or 'unknown'})")
                else:
                    reasons.append(_gait_reason(s, foot))
            angle = next((c["angle"] for c in curves if c is not None), None)
            rms, mean = [None], [None]
            base = curves[0]
            for k, c in enumerate(curves[1:], start=1):
                if c is None or base is None:
                    rms.append(None)
                    mean.append(None)
                    continue
                if c["angle"] != base["angle"]:
                    rms.append(None)
                    mean.append(None)
                    reasons[k] = f"angle {c['angle']!r}, not {base['angle']!r} as in the first session: not compared"
                    continue
                d = np.asarray(c["mean_deg"], float) - np.asarray(base["mean_deg"], float)
                rms.append(float(np.sqrt(np.mean(d ** 2))))
                mean.append(float(np.mean(d)))
            out[name] = {"angle": angle, "curves": curves, "difference_rms_deg": rms, "difference_mean_deg": mean,
                         "reasons": reasons}
    return out


def compare_summaries(summaries: Sequence[dict[str, Any]], labels: Sequence[str] | None = None) -> dict[str, Any]:
    """The comparison (JSON-able) of analyses (:func:`server.offline.analyze.summary` dicts), the
    first one the reference."""
    check_count(len(summaries))
    names = _labels(summaries, labels)
    sessions = [{"label": lab, "session": s.get("session"), "suit": s.get("suit"), "body_model": s.get("body_model"),
                 "duration_s": s.get("duration_s"), "complete_file": s.get("complete_file"),
                 "labels": s.get("labels") or {}} for lab, s in zip(names, summaries)]
    notes = []
    models = sorted({str(s.get("body_model")) for s in summaries})
    if len(models) > 1:
        notes.append(f"the body models differ ({', '.join(models)}): items a body lacks say so per session")
    for lab, s in zip(names, summaries):
        if not s.get("complete_file", True):
            notes.append(f"{lab}: the file has no summary (interrupted recording): analysed up to its last chunk")
    return {"reference": names[0], "sessions": sessions, "notes": notes,
            "curves": curve_items(summaries), "rom": rom_rows(summaries), "gait": gait_rows(summaries),
            "markers": {lab: s.get("markers") or [] for lab, s in zip(names, summaries)}}


def summary(paths: Sequence[Path], labels: Sequence[str] | None = None) -> dict[str, Any]:
    """The comparison of session files (each analysed, cached per file version)."""
    from server.offline import analyze

    check_count(len(paths))
    if labels is not None:  # checked before the analyses run
        check_labels(labels, len(paths))
    return compare_summaries([analyze.summary(Path(p)) for p in paths], labels)


# ------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------

def _fmt(v, unit: str = "") -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return str(int(v)) if unit == "" and v.is_integer() else f"{v:.4g}"
    return str(v)


def _header(labels: list[str]) -> list[str]:
    a = labels[0]
    return (list(labels) + [f"{b} − {a}" for b in labels[1:]] + [f"{b} − {a} %" for b in labels[1:]] + ["remarks"])


def _cells(row: dict, labels: list[str]) -> list:
    remarks = "; ".join(f"{lab}: {r}" for lab, r in zip(labels, row["reasons"]) if r)
    return list(row["values"]) + row["difference"][1:] + row["difference_pct"][1:] + [remarks]


def _html_table(rows: list[dict], labels: list[str], key) -> str:
    head = "<tr><th>item</th><th>unit</th>" + "".join(f"<th>{html.escape(h)}</th>" for h in _header(labels)) + "</tr>"
    body = ""
    for r in rows:
        cells = _cells(r, labels)
        body += (f"<tr><th>{html.escape(key(r))}</th><td>{html.escape(r['unit'])}</td>"
                 + "".join(f"<td>{html.escape(_fmt(v, r['unit']))}</td>" for v in cells[:-1])
                 + f"<td style='text-align:left'>{html.escape(cells[-1])}</td></tr>")
    return f"<table>{head}{body}</table>"


def _write_csv(path: Path, rows: list[dict], labels: list[str], key) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["item", "unit"] + _header(labels))
        for r in rows:
            w.writerow([key(r), r["unit"]] + ["" if v is None else (f"{v:.6g}" if isinstance(v, float) else v)
                                              for v in _cells(r, labels)])
    return path


def _curves_csv(path: Path, curves: dict, labels: list[str]) -> Path | None:
    cols = [(name, k, lab) for name, item in curves.items() for k, lab in enumerate(labels) if item["curves"][k]]
    if not cols:
        return None
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["cycle_pct"] + [f"{name} {lab} {q}" for name, _, lab in cols for q in ("mean_deg", "sd_deg")])
        for i in range(101):
            w.writerow([i] + [v for name, k, _ in cols for v in (curves[name]["curves"][k]["mean_deg"][i],
                                                                 curves[name]["curves"][k]["sd_deg"][i])])
    return path


def curves_plot(comparison: dict[str, Any]):
    """The normalised curves overlaid (rows: sides, columns: joints; each session its colour,
    SD bands, its label in the legend) as a matplotlib figure, None without any curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves, labels = comparison["curves"], [s["label"] for s in comparison["sessions"]]
    if not any(c for item in curves.values() for c in item["curves"]):
        return None
    fig, axes = plt.subplots(len(SIDES), len(CURVE_JOINTS), figsize=(13, 6), squeeze=False)
    x = np.arange(101)
    for row, (side, _) in enumerate(SIDES):
        for col, joint in enumerate(CURVE_JOINTS):
            ax, item = axes[row][col], curves[f"{joint}_{side}"]
            for k, (lab, c) in enumerate(zip(labels, item["curves"])):
                if c is None:
                    continue
                colour = COLOURS[k % len(COLOURS)]
                m, s = np.asarray(c["mean_deg"], float), np.asarray(c["sd_deg"], float)
                ax.plot(x, m, color=colour, lw=1.2, label=f"{lab} ({c['strides']} strides)")
                ax.fill_between(x, m - s, m + s, color=colour, alpha=0.15)
            ax.set_title(f"{joint}_{side}" + (f" ({item['angle']})" if item["angle"] else ""), fontsize=9)
            ax.set_xlabel("% gait cycle", fontsize=8)
            ax.set_ylabel("deg", fontsize=8)
            if ax.lines:
                ax.legend(fontsize=7)
            else:
                ax.text(0.5, 0.5, "no curve", transform=ax.transAxes, ha="center", va="center", color="0.5")
    fig.tight_layout()
    return fig


def curves_figure(comparison: dict[str, Any]) -> str | None:
    """:func:`curves_plot` as base64 PNG (None without any curve)."""
    from server.offline.figures import png

    fig = curves_plot(comparison)
    return None if fig is None else png(fig)


def html_page(comparison: dict[str, Any]) -> str:
    """The comparison report as one HTML page (plots embedded)."""
    from server.offline.markers import html_table as markers_table

    labels = [s["label"] for s in comparison["sessions"]]
    heads = "".join(f"<th>{h}</th>" for h in ("label", "session", "suit", "body model", "duration (s)", "file"))
    srows = "".join(
        f"<tr><td style='text-align:left'><span style='color:{COLOURS[k % len(COLOURS)]}'>■</span> "
        f"{html.escape(s['label'])}</td><td>{html.escape(str(s['session']))}</td><td>{html.escape(str(s['suit']))}</td>"
        f"<td>{html.escape(str(s['body_model'] or '—'))}</td><td>{_fmt(s['duration_s'])}</td>"
        f"<td>{'complete' if s['complete_file'] else 'truncated'}</td></tr>" for k, s in enumerate(comparison["sessions"]))
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in comparison["notes"])
    png = curves_figure(comparison)
    fig = (f"<img alt='normalised curves' src='data:image/png;base64,{png}'>" if png
           else "<p>No session has normalised curves.</p>")
    a = labels[0]
    crow = ""
    for name, item in comparison["curves"].items():
        strides = "".join(f"<td>{'—' if c is None else c['strides']}</td>" for c in item["curves"])
        diffs = "".join(f"<td>{_fmt(r)}</td><td>{_fmt(m)}</td>" for r, m in
                        zip(item["difference_rms_deg"][1:], item["difference_mean_deg"][1:]))
        why = "; ".join(f"{lab}: {r}" for lab, r in zip(labels, item["reasons"]) if r)
        crow += (f"<tr><th>{html.escape(name)}</th>{strides}{diffs}"
                 f"<td style='text-align:left'>{html.escape(why)}</td></tr>")
    chead = ("<tr><th>curve</th>" + "".join(f"<th>{html.escape(lab)} strides</th>" for lab in labels)
             + "".join(f"<th>{html.escape(b)} − {html.escape(a)} RMS (deg)</th><th>{html.escape(b)} − "
                       f"{html.escape(a)} mean (deg)</th>" for b in labels[1:]) + "<th>remarks</th></tr>")
    marks = "".join(f"<h3>{html.escape(lab)}</h3>{markers_table(rows, 'Times in seconds from the first frame. ')}"
                    for lab, rows in comparison["markers"].items())
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>bodycap comparison — {html.escape(' vs '.join(labels))}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1300px}}table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}th{{background:#eee}}img{{max-width:100%}}</style>
</head><body>
<h1>Sessions compared: {html.escape(' vs '.join(labels))}</h1>
<table><tr>{heads}</tr>{srows}</table>
<p>Differences are to the first session, {html.escape(a)} (B − A), and in percent of its value where that makes
sense (times, lengths, speeds, cadence, ranges of motion of at least {PCT_MIN_DEG:g}°). An item a session cannot
give has no value and the remarks say why.</p><ul>{notes}</ul>
<h2>Gait-cycle-normalised angles (mean ± SD)</h2>{fig}
<table>{chead}{crow}</table>
<h2>Gait</h2>{_html_table(comparison['gait'], labels, lambda r: r['item'])}
<h2>Range of motion</h2>{_html_table(comparison['rom'], labels, lambda r: f"{r['joint']} {r['angle']}")}
<h2>Markers</h2>{marks}
</body></html>"""


def write_report(paths: Sequence[Path], out_dir: Path | None = None,
                 labels: Sequence[str] | None = None) -> dict[str, Path]:
    """``comparison.html`` + ``.json`` + CSV of the sessions ``paths`` in ``out_dir`` (default
    ``<first stem>_comparison`` beside the first file)."""
    paths = [Path(p) for p in paths]
    check_count(len(paths))
    comparison = summary(paths, labels)
    out_dir = Path(out_dir) if out_dir else paths[0].with_name(f"{paths[0].stem}_comparison")
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [s["label"] for s in comparison["sessions"]]
    out = {"html": out_dir / "comparison.html", "json": out_dir / "comparison.json"}
    out["html"].write_text(html_page(comparison), encoding="utf-8")
    out["json"].write_text(json.dumps(comparison, indent=1), encoding="utf-8")
    out["rom_csv"] = _write_csv(out_dir / "comparison_rom.csv", comparison["rom"], names,
                                lambda r: f"{r['joint']} {r['angle']}")
    out["gait_csv"] = _write_csv(out_dir / "comparison_gait.csv", comparison["gait"], names, lambda r: r["item"])
    curves = _curves_csv(out_dir / "comparison_curves.csv", comparison["curves"], names)
    if curves is not None:
        out["curves_csv"] = curves
    return out
