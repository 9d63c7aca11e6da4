"""The files of ``deploy/`` are usable as shipped: zenoh configs load and route, systemd units
name real ``bodycap`` sub-commands and flags, the container runs ``bodycap serve`` with real flags.

The routing tests open real zenoh sessions from the shipped JSON5 files, with only their
endpoints replaced by free loopback ports (as ``--zenoh-listen``/``--zenoh-connect`` do), and
always close them.  The units are checked statically (and by ``systemd-analyze verify`` where it
is installed), an instance unit's environment through the real parser and settings.  Nothing here
may bind anything but 127.0.0.1, nor need zenohd, a running systemd or a container engine.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import shlex
import shutil
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from functools import cache
from pathlib import Path

import pytest
import zenoh

from server.cli import build_parser
from server.protocol.zenoh_config import build_config

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
ZENOH_CONFIGS = sorted((DEPLOY / "zenoh").glob("*.json5"))
UNITS = sorted((DEPLOY / "systemd").glob("*.service"))
DELIVERY_TIMEOUT_S = 5.0


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def delivered(publisher: zenoh.Session, subscriber: zenoh.Session, key: str) -> bytes | None:
    """Put on ``key`` from ``publisher`` until ``subscriber`` gets it (or the timeout): the payload."""
    got: list[bytes] = []
    event = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        got.append(sample.payload.to_bytes())
        event.set()

    subscriber.declare_subscriber(key, on_sample)
    deadline = time.monotonic() + DELIVERY_TIMEOUT_S
    while not event.is_set() and time.monotonic() < deadline:
        publisher.put(key, b"deploy-check")  # again: routes take a moment to be declared
        event.wait(0.05)
    return got[0] if got else None


# --- zenoh configurations ------------------------------------------------------------------------

def test_deploy_ships_router_server_and_node_configs():
    assert {p.name for p in ZENOH_CONFIGS} >= {"router.json5", "server-peer.json5", "node-client.json5"}


@pytest.mark.parametrize("path", ZENOH_CONFIGS, ids=lambda p: p.name)
def test_zenoh_config_loads_with_multicast_scouting_off(path):
    config = zenoh.Config.from_file(str(path))  # rejects unknown keys and bad JSON5
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize(("name", "mode"), [("router.json5", "router"), ("server-peer.json5", "peer"),
                                            ("node-client.json5", "client")])
def test_zenoh_config_has_the_mode_its_name_says(name, mode):
    assert json.loads(zenoh.Config.from_file(str(DEPLOY / "zenoh" / name)).get_json("mode")) == mode


def test_router_listens_on_port_7447_of_every_interface():
    config = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]


def test_deploy_files_use_only_documentation_or_local_addresses():
    allowed = [ipaddress.ip_network(n) for n in
               ("192.0.2.0/24", "198.51.100.0/24", "203.0.113.0/24", "127.0.0.0/8", "0.0.0.0/32")]
    offenders = []
    for path in sorted(p for p in DEPLOY.rglob("*") if p.is_file()):
        for text in re.findall(r"(?<![\d.])(\d{1,3}(?:\.\d{1,3}){3})(?![\d.])", path.read_text()):
            try:
                address = ipaddress.ip_address(text)
            except ValueError:
                continue
            if not any(address in net for net in allowed):
                offenders.append(f"{path.relative_to(REPO)}: {text}")
    assert not offenders, f"real-looking addresses in deploy/: {offenders}"


def test_router_config_routes_a_put_from_one_client_to_another():
    router_endpoint = free_endpoint()
    router_conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    router_conf.insert_json5("listen/endpoints", json.dumps([router_endpoint]))
    router_conf.insert_json5("connect/endpoints", "[]")
    node_file = DEPLOY / "zenoh" / "node-client.json5"
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_conf))
        sender = stack.enter_context(zenoh.open(build_config("node", config_file=node_file,
                                                             connect=[router_endpoint])))
        receiver = stack.enter_context(zenoh.open(build_config("client", config_file=node_file,
                                                               connect=[router_endpoint])))
        assert delivered(sender, receiver, "bodycap/lab/pose") == b"deploy-check"


def test_server_peer_gets_node_samples_through_the_router():
    # the deployment of deploy/README.md: node (client) -> router <- server (peer, own listen port)
    router_endpoint, server_endpoint = free_endpoint(), free_endpoint()
    router_conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    router_conf.insert_json5("listen/endpoints", json.dumps([router_endpoint]))
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_conf))
        server = stack.enter_context(zenoh.open(build_config(
            "server", config_file=DEPLOY / "zenoh" / "server-peer.json5",
            listen=[server_endpoint], connect=[router_endpoint])))
        node = stack.enter_context(zenoh.open(build_config(
            "node", config_file=DEPLOY / "zenoh" / "node-client.json5", connect=[router_endpoint])))
        assert delivered(node, server, "bodycap/lab/imu/pelvis") == b"deploy-check"


def test_bodycap_serve_and_node_sim_meet_through_the_router_with_the_shipped_configs(tmp_path):
    # set-up 2 of deploy/README.md on loopback: real `bodycap serve` (server-peer.json5, owning
    # 'lab-a-$*') and `bodycap node sim` (node-client.json5), both connected to a router opened
    # from router.json5; an observer on the router gets the server's frames of the node's suit
    from pipeline_helpers import FrameCollector, spawn, stop

    router_endpoint, server_endpoint = free_endpoint(), free_endpoint()
    router_conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5"))
    router_conf.insert_json5("listen/endpoints", json.dumps([router_endpoint]))
    node_file = DEPLOY / "zenoh" / "node-client.json5"
    with ExitStack() as stack:
        stack.enter_context(zenoh.open(router_conf))
        observer = stack.enter_context(zenoh.open(build_config("client", config_file=node_file,
                                                               connect=[router_endpoint])))
        frames = FrameCollector(observer, "lab-a-1")
        stack.callback(frames.close)
        server = spawn("serve", "--zenoh-config", str(DEPLOY / "zenoh" / "server-peer.json5"),
                       "--zenoh-listen", server_endpoint, "--zenoh-connect", router_endpoint,
                       "--suits", "lab-a-$*", "--http", "off", "--no-record",
                       log=tmp_path / "serve.log")
        stack.callback(stop, server)
        node = spawn("node", "sim", "--suit", "lab-a-1", "--segments", "pelvis,torso", "--duration", "20",
                     "--zenoh-config", str(node_file), "--zenoh-connect", router_endpoint,
                     log=tmp_path / "node.log")
        stack.callback(stop, node)

        def live(frame: dict) -> bool:
            return frame["segments"]["pelvis"]["status"] in ("ok", "uncalibrated")

        got = frames.wait_for(live, timeout=15.0)
        assert got is not None, (f"no live frame of lab-a-1 via the router; serve log:\n"
                                 f"{(tmp_path / 'serve.log').read_text()}\nnode log:\n"
                                 f"{(tmp_path / 'node.log').read_text()}")
        assert server.poll() is None and node.poll() is None


# --- systemd units ---------------------------------------------------------------------------------

def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """Sections of a systemd unit as lists of (key, value); continuation lines joined."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current = None
    logical: list[str] = []
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not logical and (not line or line[0] in "#;"):
            continue
        if line.endswith("\\"):
            logical.append(line[:-1].strip())
            continue
        line = " ".join([*logical, line]).strip()
        logical = []
        if line.startswith("[") and line.endswith("]"):
            current = line[1:-1]
            assert current not in sections, f"{path.name}: section [{current}] twice"
            sections[current] = []
            continue
        assert current is not None, f"{path.name}: {line!r} before any section"
        key, sep, value = line.partition("=")
        assert sep, f"{path.name}: not KEY=VALUE: {line!r}"
        sections[current].append((key.strip(), value.strip()))
    assert not logical, f"{path.name}: ends inside a continued line"
    return sections


def values(unit, section: str, key: str) -> list[str]:
    return [v for k, v in unit.get(section, []) if k == key]


def exec_start(path: Path) -> list[str]:
    (command,) = values(parse_unit(path), "Service", "ExecStart")
    return shlex.split(command)


@cache
def help_flags(*command: str) -> frozenset[str]:
    """Every ``--flag`` that ``bodycap COMMAND --help`` prints."""
    out = subprocess.run([sys.executable, "-m", "server.cli", *command, "--help"], cwd=REPO,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    return frozenset(re.findall(r"--[a-z][a-z0-9-]*", out.stdout))


def bodycap_subcommand(argv: list[str]) -> tuple[list[str], list[str]]:
    """``[.../bodycap, node, serial, --x, …]`` → (``[node, serial]``, ``[--x, …]``)."""
    assert Path(argv[0]).name == "bodycap", f"ExecStart runs {argv[0]}, not bodycap"
    words = argv[1:]
    command = [words.pop(0)]
    if command == ["node"]:
        command.append(words.pop(0))
    return command, words


def expand(args: list[str]) -> list[str]:
    """systemd's ``%i`` and ``${VAR}`` replaced by plausible values, for the real argument parser."""
    sample = {"BODYCAP_SUITS": "*", "BODYCAP_HTTP": "0.0.0.0:8000", "BODYCAP_SUIT": "lab",
              "BODYCAP_NODE_PORT": "/dev/ttyUSB0"}
    out = []
    for a in args:
        a = a.replace("%i", "pelvis")
        a = re.sub(r"\$\{(\w+)\}", lambda m: sample[m.group(1)], a)
        out.append(a)
    return out


def test_deploy_ships_the_units():
    assert {p.name for p in UNITS} == {"bodycap-server.service", "bodycap-server@.service", "bodycap-node@.service",
                                       "bodycap-router.service", "zenohd.service"}


@pytest.mark.parametrize("path", UNITS, ids=lambda p: p.name)
def test_unit_parses_restarts_on_failure_and_is_hardened(path):
    unit = parse_unit(path)
    assert {"Unit", "Service", "Install"} <= set(unit), f"{path.name}: sections {sorted(unit)}"
    assert values(unit, "Install", "WantedBy") == ["multi-user.target"]
    assert values(unit, "Service", "Restart") == ["on-failure"]
    (user,) = values(unit, "Service", "User")
    assert user and user != "root"
    assert values(unit, "Service", "NoNewPrivileges") == ["yes"]
    assert values(unit, "Service", "ProtectSystem") == ["strict"]


@pytest.mark.parametrize("name", ["bodycap-server.service", "bodycap-server@.service", "bodycap-node@.service",
                                  "bodycap-router.service"])
def test_bodycap_unit_runs_a_real_subcommand_with_existing_flags(name):
    command, args = bodycap_subcommand(exec_start(DEPLOY / "systemd" / name))
    flags = {a.split("=", 1)[0] for a in args if a.startswith("--")}
    unknown = flags - help_flags(*command)
    assert not unknown, f"{name}: `bodycap {' '.join(command)}` has no {sorted(unknown)}"
    # and the real parser accepts the whole line (values, required options, positionals)
    parsed = build_parser().parse_args([*command, *expand(args)])
    assert callable(parsed.func)


def test_server_unit_reads_tokens_from_a_file_and_may_write_its_sessions_dir():
    unit = parse_unit(DEPLOY / "systemd" / "bodycap-server.service")
    assert values(unit, "Service", "EnvironmentFile"), "tokens come from an EnvironmentFile"
    example = (DEPLOY / "systemd" / "bodycap.env.example").read_text()
    assert "BODYCAP_ADMIN_TOKEN=" in example and "BODYCAP_READ_TOKEN=" in example
    args = exec_start(DEPLOY / "systemd" / "bodycap-server.service")
    sessions = Path(args[args.index("--sessions") + 1])
    writable = [Path(p) for v in values(unit, "Service", "ReadWritePaths") for p in v.split()]
    assert any(sessions == w or w in sessions.parents for w in writable), (sessions, writable)


def systemd_environment(unit: dict, env_file: Path | None) -> dict[str, str]:
    """The environment systemd gives the service: ``Environment=`` lines, then the file's lines."""
    env: dict[str, str] = {}
    for value in values(unit, "Service", "Environment"):
        for word in shlex.split(value):
            key, _, val = word.partition("=")
            env[key] = val
    if env_file is not None:
        for line in env_file.read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                (word,) = shlex.split(line)
                key, _, val = word.partition("=")
                env[key] = val
    return env


def test_instance_units_own_their_env_file_sessions_and_ports(monkeypatch):
    # bodycap-server@a with the example environment file: its suits, ports and sessions come
    # through the real parser and the settings (BODYCAP_* variables), as systemd would pass them
    from server.commands import settings

    path = DEPLOY / "systemd" / "bodycap-server@.service"
    unit = parse_unit(path)
    assert values(unit, "Service", "EnvironmentFile") == ["/etc/bodycap/%i.env"]
    for name in list(os.environ):
        if name.startswith("BODYCAP_"):
            monkeypatch.delenv(name)
    env = systemd_environment(unit, DEPLOY / "systemd" / "bodycap-instance.env.example")
    for key, val in env.items():
        monkeypatch.setenv(key, val)
    command, args = bodycap_subcommand([a.replace("%i", "a") for a in exec_start(path)])
    parsed = build_parser().parse_args([*command, *args])
    settings.resolve(parsed, settings.serve_model(), parsed.config)
    assert parsed.suits == "lab-a-$*"
    assert parsed.http == "0.0.0.0:8001" and parsed.zenoh_listen == ["tcp/192.0.2.10:7448"]
    assert parsed.zenoh_connect == ["tcp/192.0.2.1:7447"]
    assert parsed.zenoh_config == "/etc/bodycap/server-peer.json5"
    assert parsed.sessions == "/var/lib/bodycap/a/sessions"
    writable = [p.replace("%i", "a") for v in values(unit, "Service", "ReadWritePaths") for p in v.split()]
    assert any(parsed.sessions.startswith(w + "/") for w in writable), (parsed.sessions, writable)
    assert values(unit, "Service", "StateDirectory") == ["bodycap/%i"]


def test_every_bodycap_variable_in_deploy_is_read_by_something():
    # BODYCAP_SUITS & co. are serve settings; the tokens and the web dir are read by serve/api;
    # node units pass theirs in ExecStart (${BODYCAP_SUIT})
    from server.commands import settings

    known = {settings.env_var(k) for k in settings.serve_model().model_fields} | set(settings.ENV_ONLY)
    known.add(settings.CONFIG_ENV)
    files = [p for p in DEPLOY.rglob("*") if p.is_file() and p.suffix != ".md"]
    in_exec = {v for u in UNITS for v in re.findall(r"\$\{(BODYCAP_\w+)\}", " ".join(exec_start(u)))}
    named = {(p.name, v) for p in files for v in re.findall(r"\b(BODYCAP_[A-Z_]+)\b", p.read_text())}
    unread = sorted((f, v) for f, v in named if v not in known | in_exec)
    assert not unread, f"variables nothing reads: {unread}"


def test_units_pass_systemd_analyze_verify(tmp_path):
    # executables replaced by /bin/true (bodycap and zenohd are not installed here); templates
    # verified as an instance
    if not shutil.which("systemd-analyze"):
        pytest.skip("systemd-analyze is not installed")
    copies = []
    for path in UNITS:
        text = path.read_text().replace("/opt/bodycap/venv/bin/bodycap", "/bin/true")
        text = text.replace("/usr/local/bin/zenohd", "/bin/true")
        copy = tmp_path / path.name.replace("@.", "@a.")
        copy.write_text(text)
        copies.append(copy)
    for copy in copies:
        out = subprocess.run(["systemd-analyze", "verify", str(copy)], capture_output=True, text=True,
                             timeout=60, cwd=tmp_path)
        assert out.returncode == 0, f"{copy.name}: {out.stdout}{out.stderr}"
        assert copy.name not in out.stderr, f"{copy.name}: {out.stderr}"


def test_router_unit_runs_bodycap_router_on_the_shipped_router_config_and_excludes_zenohd():
    argv = exec_start(DEPLOY / "systemd" / "bodycap-router.service")
    assert bodycap_subcommand(argv) == (["router"], ["--config", "/etc/bodycap/router.json5"])
    unit = parse_unit(DEPLOY / "systemd" / "bodycap-router.service")
    assert values(unit, "Unit", "Conflicts") == ["zenohd.service"]
    assert "/etc/bodycap/router.json5" in (DEPLOY / "README.md").read_text()


def test_zenohd_unit_runs_the_router_config():
    argv = exec_start(DEPLOY / "systemd" / "zenohd.service")
    assert Path(argv[0]).name == "zenohd"
    assert argv[1:] == ["--config", argv[2]] and Path(argv[2]).name == "router.json5"


# --- container -------------------------------------------------------------------------------------

def test_container_files_say_they_are_untested():
    for name in ("Containerfile", "compose.yaml"):
        assert "UNTESTED" in (DEPLOY / "container" / name).read_text().split("\n", 1)[0], name

def test_container_entrypoint_is_bodycap_serve_with_existing_flags():
    text = (DEPLOY / "container" / "Containerfile").read_text()
    assert re.search(r"^FROM python:3\.11-slim\s*$", text, re.M)
    assert re.search(r"^EXPOSE .*\b7447\b.*\b8000\b", text, re.M)
    match = re.search(r"^ENTRYPOINT (\[.*?\])\s*$", text.replace("\\\n", " "), re.M)
    assert match, "ENTRYPOINT [...] in exec form"
    argv = json.loads(match.group(1))
    assert argv[:2] == ["bodycap", "serve"]
    assert argv[argv.index("--http") + 1] == "0.0.0.0:8000"
    unknown = {a for a in argv[2:] if a.startswith("--")} - help_flags("serve")
    assert not unknown, unknown
    build_parser().parse_args(argv[1:])
