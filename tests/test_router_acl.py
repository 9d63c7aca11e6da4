"""``deploy/zenoh/router-acl.json5`` enforced by a real ``bodycap router`` (Python zenoh 1.10.2).

The router process loads the shipped example (only its credentials file and endpoint are
replaced, to a temporary file and a free loopback port).  Sessions log in as the example's users:
``node-s1`` (the nodes of suit s1), ``server`` and ``viewer``.  What is asserted: a real
``bodycap node sim`` of suit s1 gets its samples and liveliness tokens through; the same node
user publishing suit s2, a pose frame or a status key gets nothing through (each denied put is
sent before an allowed marker on the same link, so the marker's arrival proves the denied puts
were dropped, not late); a viewer's puts are dropped; a session with a wrong password or none
is refused.

Over mutual TLS (certificates made by the ``openssl`` command in the test's folder; skipped
without it): a router with the example's rules, its subjects matched by certificate common name,
on a ``tls/`` endpoint; a ``node sim`` with the ``node-s1`` certificate gets its samples through,
its puts on other keys are dropped, and a session without a certificate, or with one of another
CA, is refused.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
from pathlib import Path

import pytest
import zenoh

from pipeline_helpers import REPO, free_port, spawn, stop, wait_until
from server.protocol import keys

ACL_CONFIG = REPO / "deploy" / "zenoh" / "router-acl.json5"
PASSWORDS = {"node-s1": "node-s1-pw", "server": "server-pw", "viewer": "viewer-pw"}
DEADLINE_S = 30.0


class Seen:
    """Every key an observer session receives under ``bodycap/**`` (samples and liveliness)."""

    def __init__(self, session: zenoh.Session):
        self.keys: list[str] = []
        self.payloads: dict[str, list[bytes]] = {}
        self._lock = threading.Lock()
        self._entities = [session.declare_subscriber("bodycap/**", self._on),
                          session.liveliness().declare_subscriber("bodycap/**", self._on)]

    def _on(self, sample) -> None:
        with self._lock:
            key = str(sample.key_expr)
            self.keys.append(key)
            self.payloads.setdefault(key, []).append(sample.payload.to_bytes())

    def matching(self, prefix: str) -> list[str]:
        with self._lock:
            return [k for k in self.keys if k.startswith(prefix)]

    def has_payload(self, key: str, payload: bytes) -> bool:
        with self._lock:
            return payload in self.payloads.get(key, [])

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


def _session_config(endpoint: str, user: str | None, password: str | None) -> zenoh.Config:
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user is not None:
        config.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return config


def _node_config_file(tmp: Path, user: str) -> Path:
    path = tmp / f"{user}.json5"
    path.write_text(json.dumps({
        "mode": "client",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": PASSWORDS[user]}}},
    }))
    return path


@pytest.fixture
def acl_router(tmp_path):
    users = tmp_path / "zenoh-users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    text = ACL_CONFIG.read_text()
    assert '"/etc/bodycap/zenoh-users.txt"' in text
    config = tmp_path / "router-acl.json5"
    config.write_text(text.replace('"/etc/bodycap/zenoh-users.txt"', json.dumps(str(users))))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    proc = spawn("router", "--config", str(config), "--listen", endpoint, log=log)
    try:
        assert wait_until(lambda: "listening on" in log.read_text() or proc.poll() is not None, DEADLINE_S)
        assert proc.poll() is None, log.read_text()
        yield endpoint, tmp_path
        assert proc.poll() is None, f"the router died: {log.read_text()}"
    finally:
        stop(proc)


def test_a_node_user_publishes_only_its_own_suits_imu_keys(acl_router):
    endpoint, tmp = acl_router
    procs = []
    observer = zenoh.open(_session_config(endpoint, "server", PASSWORDS["server"]))
    seen = Seen(observer)
    rogue = None
    try:
        node_conf = _node_config_file(tmp, "node-s1")
        for suit in ("s1", "s2"):  # s2 with s1's credentials: the router must drop all of it
            procs.append(spawn("node", "sim", "--suit", suit, "--segments", "pelvis,torso", "--zenoh-config",
                               str(node_conf), "--zenoh-connect", endpoint, log=tmp / f"node-{suit}.log"))
        assert wait_until(lambda: len(seen.matching("bodycap/s1/imu/")) >= 50, DEADLINE_S), \
            (tmp / "node-s1.log").read_text()
        assert wait_until(lambda: {"bodycap/s1/node/pelvis", "bodycap/s1/node/torso"}
                          <= set(seen.matching("bodycap/s1/node/")), DEADLINE_S)

        rogue = zenoh.open(_session_config(endpoint, "node-s1", PASSWORDS["node-s1"]))
        denied = [keys.imu("s2", "pelvis"), keys.pose("s1"), keys.status("s1"), keys.imu("s1", "pelvis") + "/x"]
        for round_ in range(3):
            for key in denied:
                rogue.put(key, b"denied")
            rogue.put(keys.imu("s1", "pelvis"), f"marker-{round_}".encode())
            assert wait_until(lambda: seen.has_payload(keys.imu("s1", "pelvis"), f"marker-{round_}".encode()),
                              DEADLINE_S), "the allowed put never arrived"
        for proc in procs:
            assert proc.poll() is None, "a node process exited"
        print(f"router ACL: {len(seen.matching('bodycap/s1/imu/'))} s1 samples through, "
              f"{len(seen.matching('bodycap/s2/'))} s2 keys, {len(seen.matching('bodycap/s1/pose'))} pose, "
              f"{len(seen.matching('bodycap/s1/status'))} status through")
        assert seen.matching("bodycap/s2/") == []
        assert seen.matching("bodycap/s1/pose") == []
        assert seen.matching("bodycap/s1/status") == []
        assert seen.matching("bodycap/s1/imu/pelvis/") == []
    finally:
        for proc in procs:
            stop(proc)
        if rogue is not None:
            rogue.close()
        seen.close()
        observer.close()


def test_a_viewer_user_receives_but_cannot_publish(acl_router):
    endpoint, _ = acl_router
    server = zenoh.open(_session_config(endpoint, "server", PASSWORDS["server"]))
    viewer = zenoh.open(_session_config(endpoint, "viewer", PASSWORDS["viewer"]))
    seen_by_server, seen_by_viewer = Seen(server), Seen(viewer)
    queries: list[str] = []
    queryable = server.declare_queryable(keys.status("s1"), lambda q: (queries.append(str(q.key_expr)),
                                                                       q.reply(q.key_expr, b"{}")))
    try:
        # the server's frames reach the viewer once the viewer's subscription has propagated
        assert wait_until(lambda: server.put(keys.pose("s1"), b"frame")
                          or seen_by_viewer.has_payload(keys.pose("s1"), b"frame"), DEADLINE_S, interval=0.2)
        for round_ in range(3):
            viewer.put(keys.imu("s1", "pelvis"), b"from-viewer")
            viewer.put(keys.pose("s1"), b"from-viewer")
            # a query the viewer sends after its puts, on the same link: once the server has
            # answered it, allowed puts would have arrived before it
            replies = [r for r in viewer.get(keys.status("s1"), timeout=DEADLINE_S) if r.ok is not None]
            assert [r.ok.payload.to_bytes() for r in replies] == [b"{}"]
        assert len(queries) == 3
        assert not seen_by_server.has_payload(keys.imu("s1", "pelvis"), b"from-viewer")
        assert not seen_by_server.has_payload(keys.pose("s1"), b"from-viewer")
    finally:
        queryable.undeclare()
        seen_by_server.close()
        seen_by_viewer.close()
        viewer.close()
        server.close()


@pytest.mark.parametrize("password", ["wrong", None], ids=["wrong-password", "no-credentials"])
def test_a_session_without_valid_credentials_is_refused(acl_router, password):
    endpoint, _ = acl_router
    user = "node-s1" if password is not None else None
    with pytest.raises(zenoh.ZError):
        zenoh.open(_session_config(endpoint, user, password)).close()


# --- the same rules over mutual TLS, subjects by certificate common name --------------------------

def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _make_certificates(folder: Path, names: list[str], ca: str = "ca") -> None:
    """A CA ``<ca>.pem`` and, per name, ``<name>.key``/``<name>.pem`` signed by it (CN = name)."""
    folder.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2",
             "-subj", f"/CN=bodycap-test-{ca}", cwd=folder)
    for name in names:
        _openssl("req", *ec, "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=folder)
        usage = "serverAuth" if name == "router" else "clientAuth"
        alt = "DNS:localhost,IP:127.0.0.1" if name == "router" else f"DNS:{name}"
        (folder / f"{name}.ext").write_text(f"subjectAltName={alt}\nextendedKeyUsage={usage}\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=folder)


def _tls_client(certs: Path, name: str | None, ca: Path) -> dict:
    tls = {"root_ca_certificate": str(ca)}
    if name is not None:
        tls.update(enable_mtls=True, connect_private_key=str(certs / f"{name}.key"),
                   connect_certificate=str(certs / f"{name}.pem"))
    return {"mode": "client", "scouting": {"multicast": {"enabled": False}}, "transport": {"link": {"tls": tls}}}


def _open_tls(endpoint: str, certs: Path, name: str | None, ca: Path | None = None) -> zenoh.Session:
    doc = _tls_client(certs, name, ca or certs / "ca.pem")
    config = zenoh.Config.from_json5(json.dumps(doc))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(config)


@pytest.fixture
def tls_router(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("no openssl command to make test certificates")
    certs = tmp_path / "certs"
    _make_certificates(certs, ["router", "node-s1", "server", "viewer"])
    _make_certificates(tmp_path / "other", ["node-s1"], ca="other-ca")
    # the example's rules, policies and subjects, the subjects matched by certificate CN instead
    acl = json.loads(zenoh.Config.from_file(str(ACL_CONFIG)).get_json("access_control"))
    acl["subjects"] = [{"id": s["id"], "cert_common_names": s["usernames"]} for s in acl["subjects"]]
    port = free_port()
    config = tmp_path / "router-tls.json5"
    config.write_text(json.dumps({
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": {"root_ca_certificate": str(certs / "ca.pem"), "enable_mtls": True,
                                       "listen_private_key": str(certs / "router.key"),
                                       "listen_certificate": str(certs / "router.pem")}}},
        "access_control": acl,
    }))
    log = tmp_path / "router.log"
    proc = spawn("router", "--config", str(config), "--listen", f"tls/127.0.0.1:{port}", log=log)
    try:
        assert wait_until(lambda: "listening on" in log.read_text() or proc.poll() is not None, DEADLINE_S)
        assert proc.poll() is None, log.read_text()
        yield f"tls/localhost:{port}", certs, tmp_path
        assert proc.poll() is None, f"the router died: {log.read_text()}"
    finally:
        stop(proc)


def test_over_mutual_tls_a_node_certificate_publishes_only_its_suit(tls_router):
    endpoint, certs, tmp = tls_router
    observer = _open_tls(endpoint, certs, "server")
    seen = Seen(observer)
    node_conf = tmp / "node-s1-tls.json5"
    node_conf.write_text(json.dumps(_tls_client(certs, "node-s1", certs / "ca.pem")))
    node = spawn("node", "sim", "--suit", "s1", "--segments", "pelvis", "--zenoh-config", str(node_conf),
                 "--zenoh-connect", endpoint, log=tmp / "node.log")
    rogue = None
    try:
        assert wait_until(lambda: len(seen.matching("bodycap/s1/imu/")) >= 50, DEADLINE_S), \
            (tmp / "node.log").read_text()
        rogue = _open_tls(endpoint, certs, "node-s1")
        for round_ in range(3):
            rogue.put(keys.imu("s2", "pelvis"), b"denied")
            rogue.put(keys.pose("s1"), b"denied")
            rogue.put(keys.imu("s1", "pelvis"), f"marker-{round_}".encode())
            assert wait_until(lambda: seen.has_payload(keys.imu("s1", "pelvis"), f"marker-{round_}".encode()),
                              DEADLINE_S), "the allowed put never arrived"
        assert seen.matching("bodycap/s2/") == [] and seen.matching("bodycap/s1/pose") == []
        assert node.poll() is None
    finally:
        stop(node)
        if rogue is not None:
            rogue.close()
        seen.close()
        observer.close()


@pytest.mark.parametrize("who", ["no-certificate", "other-ca"])
def test_over_mutual_tls_a_session_without_a_certificate_of_the_ca_is_refused(tls_router, who):
    endpoint, certs, tmp = tls_router
    with pytest.raises(zenoh.ZError):
        if who == "no-certificate":
            _open_tls(endpoint, certs, None).close()
        else:
            _open_tls(endpoint, tmp / "other", "node-s1", ca=certs / "ca.pem").close()
