"""Plot the seed paper's rotation-table experiment (section 4.1) for paper, dkf and two-stage-ekf.

Run: ``.venv/bin/python tests/bench/plot_rotation_table.py [OUT.png]`` (default
docs/img/rotation_table.png).  Prints the largest roll/pitch of each method.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import estimators  # noqa: E402
from estimators import quaternion as quat  # noqa: E402
from estimators.evaluation.simulation import rotation_table  # noqa: E402


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "docs" / "img" / "rotation_table.png"
    rec = rotation_table()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for method, colour in (("dkf", "tab:red"), ("paper", "tab:blue"), ("two-stage-ekf", "tab:green")):
        q = estimators.estimate(rec.gyr, rec.acc, rec.mag, rec.rate_hz, method=method)
        e = np.degrees(quat.to_euler(q))
        print(f"{method:14s} max |roll| {np.abs(e[:, 0]).max():5.2f}°  max |pitch| {np.abs(e[:, 1]).max():5.2f}°")
        axes[0].plot(rec.t, e[:, 0], color=colour, label=method)
        axes[1].plot(rec.t, e[:, 1], color=colour, label=method)
        axes[2].plot(rec.t, np.degrees(np.unwrap(np.radians(e[:, 2]))), color=colour, label=method, lw=0.8)
    axes[0].set_ylabel("roll (°)")
    axes[1].set_ylabel("pitch (°)")
    axes[2].set_ylabel("yaw, unwrapped (°)")
    axes[2].set_xlabel("time (s): rest, 15 s at 50 °/s, 15 s at 110 °/s, slowing to rest")
    axes[0].legend(loc="upper left")
    axes[0].set_title("Rotation table, sensor flat at 0.3 m radius (seed paper, experiment 1)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
