"""Network namespaces for the multi-host test: one per machine of the lab, joined by a bridge.

:class:`Lab` creates, for a run, the namespaces ``bcmh<pid>-<role>`` (pid: the test process, so
parallel or aborted runs never collide) and a bridge ``br0`` in the router's namespace; every
other namespace has one veth pair whose far end is a port of that bridge, with the address
``10.77.0.<n>/24`` on its ``eth0`` (the router has ``10.77.0.1`` on ``br0``).  Nothing is
created in the test's own namespace.  :meth:`Lab.close` ends the processes it started (SIGTERM,
then SIGKILL) and deletes the namespaces; :func:`remove_stale` deletes the namespaces of runs
whose process is gone (their processes got SIGTERM when it died: :meth:`Lab.popen`).
:func:`unavailable` says why namespaces cannot be made here (or None).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
SUBNET = "10.77.0"
PREFIX = "bcmh"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def _die_with_parent() -> list[str]:
    """A prefix giving the child SIGTERM when the test process dies (``setpriv --pdeathsig``,
    util-linux; kept across the execs of ``ip netns exec``), or none where setpriv is missing."""
    return ["setpriv", "--pdeathsig", "TERM"] if shutil.which("setpriv") else []


def unavailable() -> str | None:
    """Why this machine cannot create network namespaces, or None when it can."""
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    probe = f"{PREFIX}{os.getpid()}-probe"
    done = _ip("netns", "add", probe, check=False)
    if done.returncode != 0:
        return f"`ip netns add` failed: {done.stderr.strip() or done.returncode}"
    _ip("netns", "del", probe, check=False)
    return None


def remove_stale() -> list[str]:
    """Delete the namespaces of earlier runs whose test process no longer exists."""
    removed = []
    listing = _ip("netns", "list", check=False).stdout
    for name in re.findall(rf"^({PREFIX}(\d+)-\S+)", listing, flags=re.M):
        ns, pid = name
        if not Path(f"/proc/{pid}").exists():
            _ip("netns", "del", ns, check=False)
            removed.append(ns)
    return removed


class Lab:
    def __init__(self, roles: list[str], hub: str):
        self.tag = f"{PREFIX}{os.getpid()}"
        self.hub = hub
        self.ns: dict[str, str] = {}
        self.addr: dict[str, str] = {hub: f"{SUBNET}.1"}
        self.procs: list[subprocess.Popen] = []
        try:
            self._build(roles)
        except BaseException:
            self.close()
            raise

    def _build(self, roles: list[str]) -> None:
        for role in [self.hub, *[r for r in roles if r != self.hub]]:
            name = f"{self.tag}-{role}"
            _ip("netns", "add", name)
            self.ns[role] = name
            _ip("-n", name, "link", "set", "lo", "up")
        hub = self.ns[self.hub]
        _ip("-n", hub, "link", "add", "br0", "type", "bridge")
        _ip("-n", hub, "addr", "add", f"{self.addr[self.hub]}/24", "dev", "br0")
        _ip("-n", hub, "link", "set", "br0", "up")
        for n, role in enumerate((r for r in roles if r != self.hub), start=2):
            port = f"p{n}"
            _ip("link", "add", "eth0", "netns", self.ns[role], "type", "veth", "peer", "name", port, "netns", hub)
            _ip("-n", hub, "link", "set", port, "master", "br0")
            _ip("-n", hub, "link", "set", port, "up")
            self.addr[role] = f"{SUBNET}.{n}"
            _ip("-n", self.ns[role], "addr", "add", f"{self.addr[role]}/24", "dev", "eth0")
            _ip("-n", self.ns[role], "link", "set", "eth0", "up")

    def popen(self, role: str, argv: list[str], log: Path, **kwargs) -> subprocess.Popen:
        """``argv`` run in ``role``'s namespace (``ip netns exec`` execs it: the pid is the program's).

        The child gets SIGTERM when the test process dies (:func:`_die_with_parent`), so a run
        killed outright leaves no process behind in its namespaces."""
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        with open(log, "ab") as out:
            proc = subprocess.Popen([*_die_with_parent(), "ip", "netns", "exec", self.ns[role], *argv], cwd=REPO,
                                    env=env, stdout=out, stderr=subprocess.STDOUT, **kwargs)
        self.procs.append(proc)
        return proc

    def bodycap(self, role: str, *args: str, log: Path) -> subprocess.Popen:
        return self.popen(role, [sys.executable, "-m", "server.cli", *args], log)

    def close(self) -> None:
        for proc in reversed(self.procs):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in reversed(self.procs):
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        for name in reversed(list(self.ns.values())):
            _ip("netns", "del", name, check=False)
        self.ns.clear()
