"""Multi-host: nodes, a router, two servers and a client, each in its own network namespace.

The lab of docs/lab-guide.md on one machine: five namespaces joined by a bridge in the router's
(``netns_lab.py``), each process started there with ``ip netns exec`` (``multihost_run.py``):

- router: ``bodycap router`` on 10.77.0.1:7447 and ``proxy.py`` on 10.77.0.1:7400, the nodes'
  way in (it forwards to the router and can stall the link: no ``tc netem`` here);
- nodes: ``bodycap node sim`` of suit s1 (two segments, client mode, ``node-client.json5``),
  connected through the proxy;
- srv-a, srv-b: ``bodycap serve`` (peer mode, listening on their own address, connected to the
  router, HTTP on, recording), with overlapping ``--suits`` (``*`` and ``s1``);
- client: ``observer.py``, a zenoh client of the router logging every frame and raw batch, and
  polling both servers' ``/health`` and ``/suits``.

Scenario: A owns s1, B stands by; the nodes' link stalls 2 s; the router is killed (SIGKILL) and
restarted; A is killed (SIGKILL) and B takes over.  What is asserted: each phase ends with frames
and raw samples arriving again; B stays standby until A dies (all through the router's outage:
the servers also reach each other directly) and owns s1 after; one frame sequence counter at a
time (exactly one reset, at the takeover) and no duplicated raw batch at the client; every
recording reads (A's after ``bodycap sessions recover``) with the ``mcap`` reader and
``server.session.load``; distinct session ids; A's and B's recordings share no raw sample and
B's starts after A's ends; every process still running at the end exits 0 on SIGTERM.  The gaps
each party saw are printed (docs/reliability.md, "Multi-host"); only the takeover gap is held to
a bound, a generous one (the 2 s goal is asserted on loopback by
tests/multiserver/test_serve_failover.py).

Second scenario: A's link goes down without a FIN (``ip link set eth0 down`` in its namespace:
a power cut or a pulled cable), so the others notice only when zenoh's lease expires; B takes
over; then the link comes back, both servers hold an owner token and the tie-break settles the
suit on one of them.  Asserted: B takes over, A does not exit while cut off, the suit settles on
exactly one owner (the other standby) and stays there, every process exits 0, recordings read
and session ids are distinct.  Printed, not asserted: the takeover gap, the frames of both
servers interleaving at the hand-back and the samples both recorded then.

Skips, with the reason, where namespaces cannot be created.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import netns_lab as lab_mod  # noqa: E402
from multihost_run import PHASE_S, SEGMENTS, SUIT, Run, describe, read_recordings, recorded_seqs  # noqa: E402
from pipeline_helpers import wait_until  # noqa: E402

STALL_S = 2.0
TAKEOVER_BOUND_S = 10.0  # generous: the 2 s goal is asserted on loopback elsewhere


@pytest.fixture
def lab():
    reason = lab_mod.unavailable()
    if reason is not None:
        print(f"multi-host test skipped: {reason}")
        pytest.skip(f"network namespaces unavailable: {reason}")
    lab_mod.remove_stale()
    try:
        the_lab = lab_mod.Lab(["router", "nodes", "srv-a", "srv-b", "client"], hub="router")
    except subprocess.CalledProcessError as err:  # e.g. no veth or bridge support in this kernel
        reason = f"`{' '.join(err.cmd)}` failed: {(err.stderr or '').strip()}"
        print(f"multi-host test skipped: {reason}")
        pytest.skip(f"network namespaces unavailable: {reason}")
    try:
        yield the_lab
    finally:
        the_lab.close()


def test_a_lab_survives_a_stalled_link_a_router_restart_and_a_dead_owner(lab, tmp_path):
    run = Run(lab, tmp_path)
    observed = run.observed
    run.bring_up()

    # --- the nodes' link stalls for 2 s ---------------------------------------------------------
    t_stall = time.time()
    run.proxy_command(f"stall {STALL_S}")
    assert wait_until(lambda: "resumed" in run.log("proxy").read_text(), PHASE_S)
    t_resumed = time.time()
    assert wait_until(lambda: len(observed.raw_after(t_resumed + 0.5)) >= 20, PHASE_S), run.logs("node")
    assert wait_until(lambda: len(observed.frames_after(t_resumed + 0.5)) >= 20, PHASE_S), run.logs("srv-a")
    g = run.gaps(t_stall - 1.0, time.time())
    run.report.append(f"stall {STALL_S} s of the nodes' link: client saw raw samples pause {g['raw_arrival_gap']:.2f} s "
                      f"(missing {g['raw_missing']}), frames pause {g['frame_arrival_gap']:.2f} s "
                      f"(frame time gap {g['frame_time_gap']:.2f} s)")
    assert run.standby("srv-b") == {SUIT: ["srv-a"]}

    # --- the router is killed and restarted -----------------------------------------------------
    t_kill = time.time()
    run.procs["router"].send_signal(signal.SIGKILL)
    run.procs["router"].wait(10)
    run.start_router()
    t_back = time.time()
    assert wait_until(lambda: len(observed.frames_after(t_back)) >= 20, PHASE_S), run.logs("observer", "srv-a")
    assert wait_until(lambda: len(observed.raw_after(t_back)) >= 20, PHASE_S), run.logs("node")
    assert wait_until(lambda: run.standby("srv-b") == {SUIT: ["srv-a"]} and run.owned("srv-a") == [SUIT], PHASE_S), \
        run.logs("srv-b")
    during = [h for h in observed.health.get("srv-b", []) if t_kill <= h["t"] <= t_back and h["health"]]
    assert all(h["health"]["standby"] == {SUIT: ["srv-a"]} for h in during), [h["health"]["standby"] for h in during]
    g = run.gaps(t_kill - 1.0, time.time())
    run.report.append(f"router SIGKILL + restart (listening again after {t_back - t_kill:.2f} s): client saw raw "
                      f"samples pause {g['raw_arrival_gap']:.2f} s (missing {g['raw_missing']}), frames pause "
                      f"{g['frame_arrival_gap']:.2f} s (frame time gap {g['frame_time_gap']:.2f} s); srv-b standby "
                      f"in all {len(during)} polls during the outage")

    # --- the owner dies; the standby takes over ---------------------------------------------------
    n_before = len(observed.update().frames)
    t_a_killed = time.time()
    run.procs["srv-a"].send_signal(signal.SIGKILL)
    run.procs["srv-a"].wait(10)

    def reset_index():
        f = observed.update().frames
        return next((i for i in range(max(n_before, 1), len(f)) if f[i]["seq"] < f[i - 1]["seq"]), None)

    assert wait_until(reset_index, PHASE_S), run.logs("srv-b")
    i = reset_index()
    before, after = observed.frames[i - 1], observed.frames[i]
    assert wait_until(lambda: run.standby("srv-b") == {} and run.owned("srv-b") == [SUIT], PHASE_S), run.logs("srv-b")
    assert wait_until(lambda: sorted((tmp_path / "srv-b").glob(f"{SUIT}_srv-b_*.mcap")), PHASE_S), run.logs("srv-b")
    n = len(observed.update().frames)
    assert wait_until(lambda: len(observed.update().frames) >= n + 100, PHASE_S)
    run.report.append(f"owner SIGKILL: srv-b's first frame {after['t'] - t_a_killed:.2f} s after the kill; "
                      f"{after['time'] - before['time']:.2f} s of frame time missing "
                      f"({after['t'] - before['t']:.2f} s between arrivals)")
    assert after["time"] - before["time"] <= TAKEOVER_BOUND_S

    # --- nothing crashed: every running process ends cleanly --------------------------------------
    codes = run.stop_all(skip=("srv-a",))
    run.report.append(f"exit codes after SIGTERM: {codes} (srv-a: SIGKILL, {run.procs['srv-a'].returncode})")
    assert all(code == 0 for code in codes.values()), codes

    # --- what the client saw: one counter at a time, nothing twice --------------------------------
    observed.update()
    seqs = [f["seq"] for f in observed.frames]
    resets = [k for k in range(1, len(seqs)) if seqs[k] <= seqs[k - 1]]
    raw_keys = [(r["seg"], r["seq"]) for r in observed.raw]
    run.report.append(f"client: {len(observed.frames)} frames, {len(observed.raw)} raw batches, {len(resets)} counter "
                      f"reset(s), {len(raw_keys) - len(set(raw_keys))} duplicated raw batches, {observed.bad} "
                      f"unparsable payloads")
    assert resets == [i], f"frame counters: resets at {resets}, takeover at {i}"
    assert len(raw_keys) == len(set(raw_keys)), "a raw batch arrived twice"
    assert observed.bad == 0

    # --- what the recordings hold ------------------------------------------------------------------
    files = {"srv-a": read_recordings(tmp_path / "srv-a", "srv-a", recover=True),
             "srv-b": read_recordings(tmp_path / "srv-b", "srv-b", recover=False)}
    assert files["srv-a"] and files["srv-b"], {k: len(v) for k, v in files.items()}
    assert not list((tmp_path / "srv-b").glob(f"{SUIT}_srv-a_*")) and not list((tmp_path / "srv-a").glob(f"{SUIT}_srv-b_*"))
    ids = [d.metadata["bodycap.session"]["id"] for fs in files.values() for _, d, _ in fs]
    assert len(ids) == len(set(ids)), f"duplicate session ids: {ids}"
    for seg in SEGMENTS:
        a_seq, b_seq = recorded_seqs(files["srv-a"], seg), recorded_seqs(files["srv-b"], seg)
        assert a_seq and b_seq, f"{seg}: recorded by srv-a {len(a_seq)}, by srv-b {len(b_seq)} samples"
        assert not a_seq & b_seq, f"{seg}: {len(a_seq & b_seq)} samples recorded by both servers"
    a_last = max(float(d.segments[s].time_s.max()) for _, d, _ in files["srv-a"] for s in d.segments)
    b_first = min(float(d.segments[s].time_s.min()) for _, d, _ in files["srv-b"] for s in d.segments)
    assert b_first > a_last, f"srv-b's recording starts {a_last - b_first:.3f} s before srv-a's ends"
    for owner, fs in files.items():
        run.report.extend(describe(owner, fs))
    run.report.append(f"recordings: srv-b's first sample {b_first - a_last:.2f} s after srv-a's last; "
                      f"no sample in both; session ids {ids}")
    print("\nmulti-host:\n  " + "\n  ".join(run.report))


def _set_link(lab, role: str, state: str) -> None:
    subprocess.run(["ip", "-n", lab.ns[role], "link", "set", "eth0", state], check=True, capture_output=True, timeout=20)


def _one_owner(run: Run):
    """The server owning SUIT while the other stands by for it, else None."""
    a, b = run.owned("srv-a") == [SUIT], run.owned("srv-b") == [SUIT]
    if a and not b and run.standby("srv-b") == {SUIT: ["srv-a"]}:
        return "srv-a"
    if b and not a and (run.standby("srv-a") or {}).get(SUIT) == ["srv-b"]:
        return "srv-b"
    return None


def test_an_owner_whose_host_vanishes_is_replaced_and_the_suit_settles_on_one_owner_after(lab, tmp_path):
    # A's link goes down without a word (no FIN, as a power cut or a pulled cable): the others
    # notice only when zenoh's lease expires.  When it comes back, both servers hold an owner
    # token; the tie-break (lowest id keeps it) settles the suit on one owner.
    run = Run(lab, tmp_path)
    observed = run.observed
    run.bring_up()
    n_before = len(observed.update().frames)
    t_cut = time.time()
    _set_link(lab, "srv-a", "down")
    assert wait_until(lambda: run.owned("srv-b") == [SUIT] and run.standby("srv-b") == {}, 90.0), run.logs("srv-b")
    t_b = time.time()
    assert wait_until(lambda: len(observed.frames_after(t_b)) >= 100, PHASE_S), run.logs("srv-b")
    f = observed.frames
    i = next(k for k in range(max(n_before, 1), len(f)) if f[k]["seq"] < f[k - 1]["seq"])
    cut = run.gaps(t_cut - 1.0, time.time())
    run.report.append(f"srv-a's link down: srv-b owns s1 {t_b - t_cut:.2f} s later (health poll); "
                      f"{f[i]['time'] - f[i - 1]['time']:.2f} s of frame time missing; client saw raw samples pause "
                      f"{cut['raw_arrival_gap']:.2f} s (missing {cut['raw_missing']})")
    assert run.procs["srv-a"].poll() is None, "srv-a exited while cut off"

    n_heal = len(observed.update().frames)
    t_heal = time.time()
    _set_link(lab, "srv-a", "up")
    owner = wait_until(lambda: _one_owner(run), PHASE_S)
    assert owner, (run.owned("srv-a"), run.standby("srv-a"), run.owned("srv-b"), run.standby("srv-b"))
    t_settled = time.time()
    n = len(observed.update().frames)
    assert wait_until(lambda: len(observed.update().frames) >= n + 100, PHASE_S)
    assert _one_owner(run) == owner, "ownership moved again"
    f = observed.frames
    # frames whose counter is not the previous frame's + 1, after the link came back: each is a
    # switch between the two servers' counters (one at the hand-back; more while both publish)
    switches = [k for k in range(max(n_heal, 1), len(f)) if f[k]["seq"] != f[k - 1]["seq"] + 1]
    span = f[switches[-1]]["t"] - f[switches[0]]["t"] if switches else 0.0
    both = (f"{len(switches)} frame counter switches over {span:.2f} s: both servers published" if len(switches) > 1
            else f"{len(switches)} frame counter switch: no interleaving")
    run.report.append(f"srv-a's link up: the suit settles on {owner} within {t_settled - t_heal:.2f} s "
                      f"(health poll); {both}")

    codes = run.stop_all()
    run.report.append(f"exit codes after SIGTERM: {codes}")
    assert all(code == 0 for code in codes.values()), codes
    files = {s: read_recordings(tmp_path / s, s, recover=False) for s in ("srv-a", "srv-b")}
    ids = [d.metadata["bodycap.session"]["id"] for fs in files.values() for _, d, _ in fs]
    assert len(ids) == len(set(ids)), f"duplicate session ids: {ids}"
    assert files["srv-b"], "srv-b recorded nothing after the takeover"
    for owner_, fs in files.items():
        run.report.extend(describe(owner_, fs))
    twice = {seg: len(recorded_seqs(files["srv-a"], seg) & recorded_seqs(files["srv-b"], seg)) for seg in SEGMENTS}
    run.report.append(f"samples recorded by both servers (at the hand-back): {twice}")
    print("\nmulti-host, host vanishes:\n  " + "\n  ".join(run.report))
