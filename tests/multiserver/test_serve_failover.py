"""Two ``bodycap serve`` processes with overlapping ``--suits`` behind one router; the owner is killed.

Real processes on loopback: an in-process zenoh router, two servers (each listening on its
own port, connected to the router, HTTP on), one ``bodycap node sim`` and an observer of the
pose frames.  The owner is killed with SIGKILL (no clean undeclare: its link drops); the
standby takes the suit over.  What is asserted: one sequence counter while both run, the
conflict in the standby's ``/health``, the takeover within the goal of frame time, the new
owner's recording named with its id, the directory of both, and a third server with a taken
id refused.
"""

from __future__ import annotations

import json
import signal
import sys
import urllib.request
from pathlib import Path

import pytest
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline_helpers import free_port, spawn, stop, wait_until  # noqa: E402
from server.protocol import keys  # noqa: E402
from server.protocol.zenoh_config import build_config  # noqa: E402

GAP_GOAL_S = 2.0


def _get(url: str):
    try:
        with urllib.request.urlopen(url, timeout=2.0) as reply:
            return json.loads(reply.read())
    except OSError:
        return None


def _serve(router: str, server_id: str, tmp: Path) -> tuple[object, str]:
    http = f"127.0.0.1:{free_port()}"
    proc = spawn("serve", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--zenoh-connect", router,
                 "--http", http, "--server-id", server_id, "--sessions", str(tmp / server_id),
                 "--min-stream", "0.3", log=tmp / f"{server_id}.log")
    return proc, f"http://{http}"


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = build_config("server", listen=[endpoint], connect=[])
    config.insert_json5("mode", '"router"')
    session = zenoh.open(config)
    yield endpoint, session
    session.close()


def test_the_standby_server_takes_a_killed_owners_suit_over(router, tmp_path):
    endpoint, session = router
    procs = []
    try:
        a, url_a = _serve(endpoint, "srv-a", tmp_path)
        procs.append(a)
        assert wait_until(lambda: _get(f"{url_a}/api/v1/health"), 30.0), (tmp_path / "srv-a.log").read_text()
        procs.append(spawn("node", "sim", "--suit", "s1", "--segments", "pelvis,torso", "--zenoh-connect", endpoint,
                           log=tmp_path / "node.log"))
        frames: list[tuple[int, float]] = []
        sub = session.declare_subscriber(keys.pose("s1"), lambda s: frames.append(
            (lambda d: (d["seq"], d["time"]))(json.loads(s.payload.to_bytes()))))
        assert wait_until(lambda: len(frames) > 20, 30.0), "no frames from the first server"
        b, url_b = _serve(endpoint, "srv-b", tmp_path)
        procs.append(b)
        health = wait_until(lambda: (_get(f"{url_b}/api/v1/health") or {}).get("standby"), 30.0)
        assert health == {"s1": ["srv-a"]}, (tmp_path / "srv-b.log").read_text()
        assert _get(f"{url_b}/api/v1/health")["server_id"] == "srv-b"
        assert _get(f"{url_b}/api/v1/suits") == []
        directory = wait_until(lambda: (lambda d: d if d and d["suits"] and d["suits"][0]["owner_url"] else None)(
            _get(f"{url_b}/api/v1/directory")), 10.0)
        assert [(s["suit"], s["owner"], s["owner_url"]) for s in directory["suits"]] == [("s1", "srv-a", url_a)]
        n = len(frames)
        assert wait_until(lambda: len(frames) > n + 100, 10.0)
        seqs = [s for s, _ in frames[:]]
        assert all(y == x + 1 for x, y in zip(seqs, seqs[1:])), "two sequence counters interleaved"

        # the same server id twice: the second refuses to start
        twin = spawn("serve", "--zenoh-connect", endpoint, "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
                     "--http", "off", "--server-id", "srv-a", "--no-record", log=tmp_path / "twin.log")
        procs.append(twin)
        assert twin.wait(30) == 1
        assert "already used by another server" in (tmp_path / "twin.log").read_text()

        n = len(frames)
        a.send_signal(signal.SIGKILL)
        a.wait(10)
        assert wait_until(lambda: any(frames[i][0] < frames[i - 1][0] for i in range(max(n, 1), len(frames))), 20.0), \
            (tmp_path / "srv-b.log").read_text()
        got = frames[:]
        restart = next(i for i in range(max(n, 1), len(got)) if got[i][0] < got[i - 1][0])
        gap = got[restart][1] - got[restart - 1][1]
        print(f"failover after SIGKILL: {gap:.3f} s of frame time missing (goal ≤ {GAP_GOAL_S} s)")
        assert gap <= GAP_GOAL_S
        assert wait_until(lambda: (_get(f"{url_b}/api/v1/health") or {}).get("standby") == {}, 10.0)
        status = wait_until(lambda: _get(f"{url_b}/api/v1/suits"), 10.0)
        assert [s["server_id"] for s in status] == ["srv-b"]
        assert wait_until(lambda: list((tmp_path / "srv-b").glob("s1_srv-b_*.mcap")), 20.0)
        assert not list((tmp_path / "srv-b").glob("s1_srv-a_*"))
        assert list((tmp_path / "srv-a").glob("s1_srv-a_*.mcap"))
        sub.undeclare()
    finally:
        for proc in reversed(procs):
            stop(proc)
