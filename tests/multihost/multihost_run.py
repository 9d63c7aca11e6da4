"""The lab of the multi-host tests, brought up and read: processes, the client's view, recordings.

:class:`Run` starts, in the namespaces of a :class:`netns_lab.Lab`, the router (``bodycap router`` on
10.77.0.1:7447) and ``proxy.py`` (10.77.0.1:7400, the nodes' way in), the servers
(``bodycap serve``: peer mode, listening on their own address, connected to the router, HTTP
on, recording, ``--server-id`` = the namespace's role), ``bodycap node sim`` (client mode with
``deploy/zenoh/node-client.json5``, through the proxy) and ``observer.py``; :meth:`Run.bring_up`
does it in order, waiting for each to answer.  With ``BODYCAP_MULTIHOST_LEASE_MS`` set, the
servers and the router run with that zenoh lease (``transport.link.tx.lease``, through a config
file) instead of zenoh's 10 s default.  :class:`Observed` reads the observer's JSON lines;
:func:`read_recordings` reads every session file (recovering the truncated ones with
``bodycap sessions recover``) through ``server.session.load`` and the ``mcap`` reader.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from netns_lab import Lab  # noqa: E402
from pipeline_helpers import REPO, bodycap_command, wait_until  # noqa: E402
from server.session.load import SessionData, load_session  # noqa: E402

SUIT = "s1"
SEGMENTS = ("pelvis", "torso")
START_S = 90.0        # a process's first answer on a busy 2-core machine
PHASE_S = 45.0        # data flowing again after an event
ROUTER_PORT, PROXY_PORT, HTTP_PORT, PEER_PORT = 7447, 7400, 8000, 7448


class Observed:
    """The observer's JSON lines, read incrementally."""

    def __init__(self, path: Path):
        self.path = path
        self._offset = 0
        self._rest = b""
        self.frames: list[dict] = []
        self.raw: list[dict] = []
        self.health: dict[str, list[dict]] = {}
        self.bad = 0

    def update(self) -> "Observed":
        if not self.path.exists():
            return self
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            data = f.read()
        self._offset += len(data)
        *lines, self._rest = (self._rest + data).split(b"\n")
        for line in lines:
            doc = json.loads(line)
            kind = doc["k"]
            if kind == "f":
                self.frames.append(doc)
            elif kind == "r":
                self.raw.append(doc)
            elif kind == "h":
                self.health.setdefault(doc["srv"], []).append(doc)
            else:
                self.bad += 1
        return self

    def last_health(self, srv: str) -> dict | None:
        polls = self.update().health.get(srv) or []
        return polls[-1] if polls else None

    def frames_after(self, t: float) -> list[dict]:
        return [f for f in self.update().frames if f["t"] > t]

    def raw_after(self, t: float) -> list[dict]:
        return [r for r in self.update().raw if r["t"] > t]


def _max_gap(values: list[float]) -> float:
    return max((b - a for a, b in zip(values, values[1:])), default=0.0)


def _window(items: list[dict], t0: float, t1: float) -> list[dict]:
    return [x for x in items if t0 <= x["t"] <= t1]


def _raw_missing(raw: list[dict]) -> dict[str, int]:
    """Samples missing per segment: holes in the sequence numbers of the batches seen."""
    missing: dict[str, int] = {}
    nxt: dict[str, int] = {}
    for r in sorted(raw, key=lambda r: (r["seg"], r["seq"])):
        seg = r["seg"]
        if seg in nxt and r["seq"] > nxt[seg]:
            missing[seg] = missing.get(seg, 0) + r["seq"] - nxt[seg]
        nxt[seg] = max(nxt.get(seg, 0), r["seq"] + r["n"])
        missing.setdefault(seg, 0)
    return missing


def _log_has(path: Path, text: str) -> bool:
    return path.exists() and text in path.read_text(errors="replace")


def _read_with_mcap(path: Path) -> int:
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, f"{path}: no summary"
        return sum(1 for _ in reader.iter_messages())


def read_recordings(folder: Path, owner: str, recover: bool) -> list[tuple[Path, SessionData, int]]:
    """``(path, loaded session, messages read by the mcap reader)`` of every file of SUIT in
    ``folder``; a truncated file is recovered first when ``recover`` (else it is an error)."""
    out = []
    for path in sorted(folder.glob(f"{SUIT}_{owner}_*.mcap")):
        if path.stem.endswith(".recovered"):
            continue
        data = load_session(path)
        if not data.complete:
            assert recover, f"{path.name} of a cleanly stopped server is incomplete: {data.read_error}"
            done = subprocess.run(bodycap_command("sessions", "recover", str(path)), capture_output=True,
                                  text=True, timeout=120, cwd=REPO)
            assert done.returncode == 0, done.stderr
            path = path.with_name(path.stem + ".recovered.mcap")
            data = load_session(path)
        assert data.complete, f"{path.name}: {data.read_error}"
        out.append((path, data, _read_with_mcap(path)))
    return out


def describe(owner: str, files: list[tuple[Path, SessionData, int]]) -> list[str]:
    lines = []
    for path, data, messages in files:
        n_raw = sum(len(s.seq) for s in data.segments.values())
        holes = {seg: int((d[d > 1] - 1).sum()) for seg, s in data.segments.items()
                 for d in [np.diff(np.sort(s.seq.astype(np.int64)))]}
        lines.append(f"recording {owner}: {path.name}: {messages} messages, {n_raw} raw samples "
                     f"(missing inside: {holes}), {len(data.frames)} frames")
    return lines


def recorded_seqs(files, segment: str) -> set[int]:
    return {int(s) for _, d, _ in files if segment in d.segments for s in d.segments[segment].seq}


class Run:
    """One run of the lab: its processes (by name), logs and the client's view."""

    def __init__(self, lab: Lab, tmp: Path):
        self.lab = lab
        self.tmp = tmp
        self.ip = lab.addr
        self.router_ep = f"tcp/{self.ip['router']}:{ROUTER_PORT}"
        self.proxy_ep = f"tcp/{self.ip['router']}:{PROXY_PORT}"
        self.observed = Observed(tmp / "observed.jsonl")
        self.procs: dict[str, subprocess.Popen] = {}
        self.report: list[str] = []
        self._routers = 0

    def log(self, name: str) -> Path:
        return self.tmp / f"{name}.log"

    def logs(self, *names: str) -> str:
        return "\n".join(f"--- {n}\n" + (self.log(n).read_text(errors="replace") if self.log(n).exists() else "")
                         for n in names)

    def url(self, server: str) -> str:
        return f"http://{self.ip[server]}:{HTTP_PORT}"

    def start_router(self) -> subprocess.Popen:
        self._routers += 1
        name = "router" if self._routers == 1 else f"router{self._routers}"
        proc = self.procs["router"] = self.lab.bodycap("router", "router", "--listen", self.router_ep,
                                                       *self._lease_config(name, "router"), log=self.log(name))
        assert wait_until(lambda: _log_has(self.log(name), "listening on") or proc.poll() is not None, START_S)
        assert proc.poll() is None, self.logs(name)
        return proc

    def start_proxy(self) -> subprocess.Popen:
        proc = self.procs["proxy"] = self.lab.popen(
            "router", [sys.executable, str(HERE / "proxy.py"), f"{self.ip['router']}:{PROXY_PORT}",
                       f"{self.ip['router']}:{ROUTER_PORT}"], self.log("proxy"), stdin=subprocess.PIPE, text=True)
        assert wait_until(lambda: _log_has(self.log("proxy"), "ready"), START_S), self.logs("proxy")
        return proc

    def proxy_command(self, line: str) -> None:
        self.procs["proxy"].stdin.write(line + "\n")
        self.procs["proxy"].stdin.flush()

    def _lease_config(self, name: str, mode: str, option: str = "--config") -> list[str]:
        """``[option, FILE]``: a zenoh config with ``BODYCAP_MULTIHOST_LEASE_MS`` as the lease, when
        that is set (docs/reliability.md, "Multi-host"); else nothing (zenoh's 10 s default)."""
        lease_ms = os.environ.get("BODYCAP_MULTIHOST_LEASE_MS")
        if not lease_ms:
            return []
        conf = self.tmp / f"{name}-zenoh.json5"
        conf.write_text(json.dumps({"mode": mode, "scouting": {"multicast": {"enabled": False}},
                                    "transport": {"link": {"tx": {"lease": int(lease_ms)}}}}))
        return [option, str(conf)]

    def serve(self, name: str, suits: str) -> subprocess.Popen:
        extra = self._lease_config(name, "peer", "--zenoh-config")
        self.procs[name] = self.lab.bodycap(
            name, "serve", "--zenoh-listen", f"tcp/{self.ip[name]}:{PEER_PORT}", "--zenoh-connect", self.router_ep,
            "--http", f"{self.ip[name]}:{HTTP_PORT}", "--server-id", name, "--suits", suits,
            "--sessions", str(self.tmp / name), "--min-stream", "0.3", *extra, log=self.log(name))
        return self.procs[name]

    def standby(self, name: str):
        return ((self.observed.last_health(name) or {}).get("health") or {}).get("standby")

    def owned(self, name: str) -> list[str]:
        return [s["suit"] for s in (self.observed.last_health(name) or {}).get("suits") or []]

    def bring_up(self) -> None:
        """Router, proxy, srv-a (``--suits '*'``), the observer, the node, srv-b (``--suits s1``):
        returns once srv-a's frames reach the client and srv-b stands by."""
        self.start_router()
        self.start_proxy()
        self.serve("srv-a", "*")
        self.procs["observer"] = self.lab.popen(
            "client", [sys.executable, str(HERE / "observer.py"), SUIT, self.router_ep, str(self.observed.path),
                       f"srv-a={self.url('srv-a')}", f"srv-b={self.url('srv-b')}"], self.log("observer"))
        assert wait_until(lambda: (self.observed.last_health("srv-a") or {}).get("health"), START_S), \
            self.logs("srv-a", "observer")
        self.procs["node"] = self.lab.bodycap(
            "nodes", "node", "sim", "--suit", SUIT, "--segments", ",".join(SEGMENTS),
            "--zenoh-config", str(REPO / "deploy" / "zenoh" / "node-client.json5"),
            "--zenoh-connect", self.proxy_ep, log=self.log("node"))
        assert wait_until(lambda: len(self.observed.frames_after(0)) >= 100, START_S), self.logs("node", "srv-a")
        self.serve("srv-b", SUIT)
        assert wait_until(lambda: self.standby("srv-b") == {SUIT: ["srv-a"]}, START_S), self.logs("srv-b")
        assert self.owned("srv-a") == [SUIT] and self.owned("srv-b") == []

    def gaps(self, t0: float, t1: float) -> dict:
        """What the client saw between t0 and t1: the longest pause of raw samples (first segment)
        and of frames (arrival and frame time), and the raw samples missing per segment."""
        raw = _window(self.observed.update().raw, t0, t1)
        frames = _window(self.observed.frames, t0, t1)
        return {"raw_arrival_gap": _max_gap([r["t"] for r in raw if r["seg"] == SEGMENTS[0]]),
                "raw_missing": _raw_missing(raw),
                "frame_arrival_gap": _max_gap([f["t"] for f in frames]),
                "frame_time_gap": _max_gap([f["time"] for f in frames])}

    def stop_all(self, skip: tuple[str, ...] = ()) -> dict[str, object]:
        """Asserts every process (but ``skip``) still runs, then SIGTERMs them: their exit codes."""
        crashed = {n: p.returncode for n, p in self.procs.items() if n not in skip and p.poll() is not None}
        assert not crashed, f"exited during the run: {crashed}\n" + self.logs(*crashed)
        self.procs["proxy"].stdin.close()
        codes: dict[str, object] = {}
        for name in ("node", "observer", "srv-b", "srv-a", "proxy", "router"):
            proc = self.procs.get(name)
            if proc is None or name in skip:
                continue
            if proc.poll() is None:
                proc.terminate()
            try:
                codes[name] = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                codes[name] = f"hung ({proc.wait()})"
        return codes
