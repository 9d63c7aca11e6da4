"""The accuracy benchmark: the project's methods beside VQF and x-io Fusion on BROAD trials.

``run(broad_dir, methods)`` estimates every trial with every method in one run and scores it
with the official BROAD metric (estimators.evaluation.broad); ``format_table`` prints it per trial and per
group; ``bodycap bench accuracy --broad DIR`` is the command around it.  Peers come from the
dev extras (``vqf``, ``imufusion``); a missing peer is reported, not fatal.

Never imports the server or the API.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import estimators
from estimators.evaluation import broad
from estimators.frames import GRAVITY

OUR_METHODS = ("two-stage-ekf", "two-stage-ekf-6d", "two-stage-ekf-offline", "paper", "dkf")
PEERS = ("vqf-9d", "vqf-6d", "vqf-offline-9d", "xio-fusion-9d")
METRICS = ("total", "heading", "inclination")


def _peer(name: str, trial: broad.Trial) -> np.ndarray:
    g = np.ascontiguousarray(trial.gyr)
    a = np.ascontiguousarray(trial.acc)
    m = np.ascontiguousarray(trial.mag)
    ts = 1.0 / trial.rate_hz
    if name in ("vqf-9d", "vqf-6d"):
        from vqf import VQF

        out = VQF(ts).updateBatch(g, a, m)
        return out["quat9D"] if name == "vqf-9d" else out["quat6D"]
    if name == "vqf-offline-9d":
        from vqf import offlineVQF

        return offlineVQF(g, a, m, ts, {})["quat9D"]
    if name == "xio-fusion-9d":
        import imufusion

        settings = imufusion.AhrsSettings()
        # imufusion's AhrsSettings constructor ignores its convention keyword: set the attribute
        settings.convention = imufusion.CONVENTION_ENU
        settings.sample_rate = trial.rate_hz
        ahrs = imufusion.Ahrs()
        ahrs.set_settings(settings)
        q = np.empty((trial.n, 4))
        gd = np.degrees(g)
        ag = a / GRAVITY  # Fusion takes the accelerometer in g
        for i in range(trial.n):
            ahrs.update(gd[i], ag[i], m[i])
            q[i] = ahrs.get_quaternion()
        return q
    raise ValueError(f"unknown peer {name!r}; choose from {', '.join(PEERS)}")


def _ours(method: str, trials: list[broad.Trial], params: dict) -> list[np.ndarray]:
    rate = trials[0].rate_hz
    if any(abs(t.rate_hz - rate) > 1e-9 for t in trials):
        return [q for t in trials for q in _ours(method, [t], params)]
    six_d = method.endswith("-6d")
    base = method[: -len("-6d")] if six_d else method
    recs = [(t.gyr, t.acc, None if six_d else t.mag) for t in trials]
    return estimators.estimate_many(recs, rate, method=base, **params)


def run(broad_dir, methods=None, peers=None, params: dict | None = None, progress=None) -> dict:
    """Score every method on every trial.  Returns a JSON-ready dict (see ``format_table``)."""
    files = broad.list_trials(broad_dir)
    trials = [broad.load_trial(p) for p in files]
    methods = list(OUR_METHODS if methods is None else methods)
    peers = list(PEERS if peers is None else peers)
    results: dict[str, dict[str, dict[str, float]]] = {}
    timing: dict[str, float] = {}
    notes: list[str] = []
    for m in methods:
        if m.removesuffix("-6d") not in estimators.METHODS:
            raise ValueError(f"unknown method {m!r}; choose from {', '.join(OUR_METHODS)}")
        t0 = time.perf_counter()
        qs = _ours(m, trials, params or {})
        timing[m] = time.perf_counter() - t0
        results[m] = {t.name: broad.rmse(q, t) for t, q in zip(trials, qs)}
        if progress:
            progress(m)
    for p in peers:
        t0 = time.perf_counter()
        try:
            results[p] = {t.name: broad.rmse(_peer(p, t), t) for t in trials}
        except ImportError as exc:
            notes.append(f"{p}: not installed ({exc.name}); install the dev extras to compare")
            continue
        timing[p] = time.perf_counter() - t0
        if progress:
            progress(p)
    groups: dict[str, list[str]] = {}
    for t in trials:
        for g in t.groups:
            groups.setdefault(g, []).append(t.name)
    summary = {
        name: {
            "mean": {k: float(np.mean([r[t][k] for t in r])) for k in METRICS},
            "groups": {g: float(np.mean([r[t]["total"] for t in members])) for g, members in groups.items()},
        }
        for name, r in results.items()
    }
    return {
        "broad_dir": str(Path(broad_dir)),
        "trials": [t.name for t in trials],
        "groups": groups,
        "results": results,
        "summary": summary,
        "seconds": timing,
        "notes": notes,
        "params": params or {},
    }


def format_table(report: dict) -> str:
    """Per-trial total RMSE, per-group means and the mean total/heading/inclination, in degrees."""
    names = list(report["results"])
    width = max(12, *(len(n) for n in names))
    lines = []
    head = f"{'trial (total RMSE, °)':36s}" + "".join(f"{n:>{width + 1}s}" for n in names)
    lines += [head, "-" * len(head)]
    for t in report["trials"]:
        lines.append(f"{t[:36]:36s}" + "".join(f"{report['results'][n][t]['total']:>{width + 1}.2f}" for n in names))
    lines.append("-" * len(head))
    for g in report["groups"]:
        lines.append(f"{'group ' + g:36s}" + "".join(f"{report['summary'][n]['groups'][g]:>{width + 1}.2f}" for n in names))
    lines.append("-" * len(head))
    for k in METRICS:
        lines.append(f"{'mean ' + k:36s}" + "".join(f"{report['summary'][n]['mean'][k]:>{width + 1}.2f}" for n in names))
    lines.append(f"{'run time (s)':36s}" + "".join(f"{report['seconds'].get(n, float('nan')):>{width + 1}.1f}" for n in names))
    for note in report["notes"]:
        lines.append(f"note: {note}")
    return "\n".join(lines)
