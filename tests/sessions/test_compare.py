"""Sessions side by side (``bodycap analyze A B ...``, server/offline/compare.py) and markers in the
reports, on simulated sessions recorded through the real recorder."""

from __future__ import annotations

import argparse
import csv
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from server.commands import analyze as analyze_cmd  # noqa: E402
from server.offline import analyze, compare, markers  # noqa: E402
from server.session import store  # noqa: E402

from tests.sessions.helpers import simulated_session  # noqa: E402

SLOW = {"speed_m_s": 0.9, "cadence_spm": 100.0}
FAST = {"speed_m_s": 1.3, "cadence_spm": 120.0}


def _cli(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    analyze_cmd.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


@pytest.fixture(scope="module")
def walks(tmp_path_factory):
    """Two walks (slow, labelled alice / pre; fast, unlabelled), one arm session without legs, one
    standing still; each with a marker."""
    d = tmp_path_factory.mktemp("walks")
    slow = simulated_session(d / "slow", suit="slow", duration_s=12.0, seed=3,
                             events=((5.0, "marker", {"label": "turn <left>", "source": "api"}),
                                     (6.0, "marker", {"label": 7, "source": "api"}),
                                     (8.0, "marker", {"label": "trigger", "source": "sync"})), **SLOW)
    store.relabel(slow, {"subject": "alice", "trial": "pre"})
    fast = simulated_session(d / "fast", suit="fast", duration_s=12.0, seed=4,
                             events=((7.0, "marker", {"label": "post-1", "source": "api"}),), **FAST)
    arms = simulated_session(d / "arms", suit="arms", preset="upper_body", motion="arm-swing", duration_s=8.0)
    still = simulated_session(d / "still", suit="still", motion="still", duration_s=8.0)
    return {"slow": slow, "fast": fast, "arms": arms, "still": still}


def _row(rows, item):
    return next(r for r in rows if r.get("item", f"{r.get('joint')} {r.get('angle')}") == item)


def test_differences_are_those_of_each_sessions_own_analysis(walks):
    a, b = analyze.summary(walks["slow"]), analyze.summary(walks["fast"])
    c = compare.summary([walks["slow"], walks["fast"]])
    assert [s["label"] for s in c["sessions"]] == ["alice / pre", walks["fast"].stem] and c["reference"] == "alice / pre"
    for foot in ("foot_l", "foot_r"):
        for key in ("stride_time_s", "stride_length_m", "speed_m_s", "stance_pct"):
            r = _row(c["gait"], f"{foot} {key}")
            va, vb = a["gait"]["feet"][foot][key], b["gait"]["feet"][foot][key]
            assert r["values"] == [va, vb] and r["difference"][1] == pytest.approx(vb - va)
            assert r["reasons"] == [None, None]
        speed = _row(c["gait"], f"{foot} speed_m_s")
        assert speed["difference"][1] == pytest.approx(FAST["speed_m_s"] - SLOW["speed_m_s"], abs=0.1)
        assert speed["difference_pct"][1] == pytest.approx(100 * speed["difference"][1] / speed["values"][0])
        assert _row(c["gait"], f"{foot} stride_time_s")["difference"][1] < 0  # faster cadence: shorter strides
        assert _row(c["gait"], f"{foot} stance_pct")["difference_pct"][1] is None  # percentage points only
    cad = _row(c["gait"], "cadence_spm")
    assert cad["difference"][1] == pytest.approx(b["gait"]["cadence_spm"] - a["gait"]["cadence_spm"])
    assert cad["difference_pct"][1] == pytest.approx(20.0, abs=2.0)
    own = {(j["joint"], j["angle"]): j["range_of_motion_deg"] for j in a["joints"]}
    other = {(j["joint"], j["angle"]): j["range_of_motion_deg"] for j in b["joints"]}
    assert {(r["joint"], r["angle"]) for r in c["rom"]} == set(own) | set(other)
    for r in c["rom"]:
        key = (r["joint"], r["angle"])
        assert r["difference"][1] == pytest.approx(other[key] - own[key])
    knee = c["curves"]["knee_l"]
    ca, cb = a["gait"]["normalised_curves"]["knee_l"], b["gait"]["normalised_curves"]["knee_l"]
    assert knee["curves"] == [ca, cb]
    d = [y - x for x, y in zip(ca["mean_deg"], cb["mean_deg"])]
    assert knee["difference_mean_deg"][1] == pytest.approx(sum(d) / len(d))
    assert knee["difference_rms_deg"][1] >= abs(knee["difference_mean_deg"][1])


def test_legends_carry_the_labels(walks):
    c = compare.summary([walks["slow"], walks["fast"]], ["pre", "post"])
    fig = compare.curves_plot(c)
    try:
        texts = [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]
    finally:
        plt.close(fig)
    assert len(fig.axes) == 6
    assert any(t.startswith("pre (") for t in texts) and any(t.startswith("post (") for t in texts)
    page = compare.html_page(c)
    assert "post − pre" in page and "turn &lt;left&gt;" in page and "post-1" in page


def test_the_cli_writes_the_comparison_files(walks, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert _cli("analyze", str(walks["slow"]), str(walks["fast"]), "-o", str(out), "--labels", "pre, post") == 0
    printed = capsys.readouterr().out
    for name in ("comparison.html", "comparison.json", "comparison_rom.csv", "comparison_gait.csv",
                 "comparison_curves.csv"):
        assert (out / name).is_file() and name in printed
    doc = json.loads((out / "comparison.json").read_text())
    assert [s["label"] for s in doc["sessions"]] == ["pre", "post"]
    with open(out / "comparison_gait.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:5] == ["item", "unit", "pre", "post", "post − pre"]
    speed = next(r for r in rows if r[0] == "foot_l speed_m_s")
    assert float(speed[4]) == pytest.approx(_row(doc["gait"], "foot_l speed_m_s")["difference"][1], rel=1e-4)
    with open(out / "comparison_curves.csv", newline="") as fh:
        head = next(csv.reader(fh))
    assert "knee_l pre mean_deg" in head and "knee_r post sd_deg" in head
    assert "post − pre" in (out / "comparison.html").read_text()


def test_one_file_keeps_the_single_report_with_its_markers(walks, tmp_path):
    out = tmp_path / "one"
    assert _cli("analyze", str(walks["slow"]), "-o", str(out)) == 0
    assert (out / "report.html").is_file() and not (out / "comparison.html").exists()
    page = (out / "report.html").read_text()
    assert "<h2>Markers</h2>" in page and "turn &lt;left&gt;" in page and "trigger" in page
    a = analyze.analyze(walks["slow"])
    assert [(m["label"], m["source"]) for m in a.markers] == [("turn <left>", "api"), ("trigger", "sync")]
    assert a.markers[1]["time_s"] - a.markers[0]["time_s"] == pytest.approx(3.0, abs=1e-3)
    assert a.markers[0]["time_s"] == pytest.approx(5.0, abs=0.05)  # from the first frame
    assert any("1 marker event(s) without a text label" in n for n in a.notes)
    assert analyze.summary(walks["slow"])["markers"] == a.markers
    assert a.body_model == "full_body"


def test_markers_are_drawn_as_vertical_lines():
    fig, ax = plt.subplots()
    try:
        rows = [{"time_s": 1.0, "label": "a", "source": "api"}, {"time_s": 2.5, "label": "b", "source": "sync"}]
        markers.draw(ax, [101.0, 102.5], rows, 100.0)
        xs = sorted(line.get_xdata()[0] for line in ax.lines)
        assert xs == [1.0, 2.5] and [t.get_text() for t in ax.texts] == ["a", "b"]
    finally:
        plt.close(fig)


def test_sessions_without_feet_or_walking_say_so_per_item(walks, tmp_path):
    c = compare.summary([walks["slow"], walks["arms"], walks["still"]])
    assert any("body models differ" in n for n in c["notes"])
    speed = _row(c["gait"], "foot_l speed_m_s")
    assert speed["values"][1] is None and speed["difference"][1] is None
    assert "no feet" in speed["reasons"][1]
    stride = _row(c["gait"], "foot_r stride_time_s")
    assert stride["values"][2] is None and "no walking" in stride["reasons"][2]
    knee = c["curves"]["knee_l"]
    assert knee["curves"][1] is None and "no joint knee_l in its body model (upper_body)" in knee["reasons"][1]
    assert knee["curves"][2] is None and knee["reasons"][2]
    hip = _row(c["rom"], "hip_l flexion")
    assert hip["values"][1] is None and "no joint hip_l" in hip["reasons"][1]
    shared = [r for r in c["rom"] if r["values"][1] is not None and r["values"][0] is not None]
    assert shared and all(r["difference"][1] == pytest.approx(r["values"][1] - r["values"][0]) for r in shared)
    paths = compare.write_report([walks["slow"], walks["arms"], walks["still"]], tmp_path / "mixed")
    assert "no feet" in paths["html"].read_text()


def test_bad_input_is_refused_clearly(walks, tmp_path, capsys):
    assert _cli("analyze", str(walks["slow"]), "--labels", "a") == 2
    assert "--labels needs two or more files" in capsys.readouterr().err
    assert _cli("analyze", str(walks["slow"]), str(tmp_path / "none.mcap")) == 2
    assert "none.mcap is not a file" in capsys.readouterr().err
    many = [str(walks["slow"])] * (compare.MAX_SESSIONS + 1)
    assert _cli("analyze", *many) == 2
    assert f"at most {compare.MAX_SESSIONS} sessions" in capsys.readouterr().err
    assert _cli("analyze", str(walks["slow"]), str(walks["fast"]), "--labels", "a,b,c") == 2
    assert "3 label(s) given for 2 sessions" in capsys.readouterr().err
    assert _cli("analyze", str(walks["slow"]), str(walks["fast"]), "--labels", "a,a") == 2
    assert "labels repeat" in capsys.readouterr().err
    with pytest.raises(compare.CompareError, match="at least 2"):
        compare.summary([walks["slow"]])
    assert not (tmp_path / "none_comparison").exists()


def test_labels_default_to_subject_and_trial_and_stay_distinct():
    two = [{"session": "x_1", "labels": {"subject": "bob"}}, {"session": "x_2", "labels": {"subject": "bob"}},
           {"session": "x_3", "labels": {}}, {"session": "x_4", "labels": {"trial": "left"}}]
    assert compare._labels(two, None) == ["bob", "bob (2)", "x_3", "left"]
