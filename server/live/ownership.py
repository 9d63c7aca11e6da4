"""Suit ownership between servers, the server's identity and the directory of the zenoh network.

Each server has a **server id** (a name by the rule of ``server.protocol.keys``: given with
``--server-id``, or generated once and kept in ``<state dir>/server-id``, :func:`resolve_server_id`).
At start (:meth:`Ownership.start`) it

- follows the server, owner and node tokens with liveliness subscribers and lets the tokens
  already on the network arrive (their history, :data:`SETTLE_S`), so a suit owned before this
  server started is never claimed;
- refuses to start (:class:`ServerIdTaken`) when a server token ``bodycap/@servers/<id>`` with
  its own id already exists: another server runs with the same id;
- declares that token and a queryable on the same key answering its info
  (``{"server_id", "api_url", "suits", "standby"}``, JSON).

**Claiming** (:meth:`Ownership.owns`, asked by the ingest through the registry before a node of
a suit is admitted): a suit with another server's owner token is *standby* — its samples are
not admitted, so it is not fused, published or recorded; the conflict is logged once, listed in
``/health`` and the directory and counted in the metrics.  A suit without one is claimed: this
server declares ``bodycap/<suit>/owner/<id>``.  When the owner's token goes (its process ended
or its link dropped), the next sample of the suit claims it here (**standby failover**).

**Tie-break**: two servers that claim the same suit at the same moment both see the other's
token; the one with the lexicographically *lowest* server id keeps it, the other withdraws its
token and releases the suit (``on_lost``) back to standby.

**Directory** (:meth:`Ownership.directory`): every suit with an owner or node token and every
server with a server token, with the owner's API URL read from its info queryable by a
background thread every :data:`REFRESH_S` (and when a server appears) — the directory itself is a
cached view that never waits on the network.

Zenoh callbacks here only update tables under a lock (declaring or undeclaring a token at most);
they never query.  This module must never import ``api``.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
import threading
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from server.protocol import keys
from server.schemas import Directory, DirectoryServer, DirectorySuit

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

REFRESH_S = 2.0          # period of the servers' info refresh
QUERY_TIMEOUT_S = 1.0    # info queries
SETTLE_S = 0.5           # at start: time for the tokens already on the network to arrive
ID_FILE = "server-id"


class ServerIdTaken(RuntimeError):
    """Another server on the zenoh network already runs with this server id."""


def generated_server_id() -> str:
    """``<host>-<6 hex>``: the host name reduced to the name rule, and a random part."""
    host = re.sub(r"[^a-z0-9-]+", "-", socket.gethostname().lower()).strip("-")[:40] or "server"
    return f"{host}-{uuid.uuid4().hex[:6]}"


def resolve_server_id(explicit: str | None, state_dir: str | os.PathLike | None) -> str:
    """The server id: ``explicit`` if given (validated), else the one kept in ``state_dir``
    (created there on first use); ValueError for an invalid id or an unwritable directory."""
    if explicit:
        return keys.check_name(explicit, "server id")
    if state_dir is None:
        return generated_server_id()
    path = Path(state_dir) / ID_FILE
    try:
        kept = path.read_text().strip()
    except FileNotFoundError:
        kept = ""
    except OSError as err:
        raise ValueError(f"cannot read the server id from {path}: {err}") from None
    if kept:
        return keys.check_name(kept, f"server id in {path}")
    new = generated_server_id()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(new + "\n")
    except OSError as err:
        raise ValueError(f"cannot keep the server id in {path}: {err}; give --server-id") from None
    return new


class Ownership:
    """Owner tokens of this server, the tokens of the others, and the directory (module docstring).

    ``suits`` is this server's ``--suits`` chunk expression; ``on_lost(suit)`` runs (on a zenoh
    thread) when a tie-break takes a claimed suit away.  Without :meth:`start` (no zenoh
    session) every suit is owned and nothing is declared.
    """

    def __init__(self, server_id: str, suits: str = "*", api_url: str | None = None,
                 on_lost: Callable[[str], None] | None = None):
        self.server_id = keys.check_name(server_id, "server id")
        self.suits = suits
        self.api_url = api_url
        self.on_lost = on_lost
        self.session: zenoh.Session | None = None
        self._lock = threading.Lock()
        self._owned: dict[str, object] = {}          # suit → its owner token (None without a session)
        self._others: dict[str, set[str]] = {}       # suit → other servers holding an owner token
        self._nodes: dict[str, set[str]] = {}        # suit → segments with a node token
        self._servers: set[str] = set()              # other servers with a server token
        self._info: dict[str, dict] = {}             # server id → its info answer
        self._standby: set[str] = set()
        self.takeovers = 0      # suits claimed after another owner's token went
        self.yielded = 0        # claims given up to a lower server id
        self._entities: list = []
        self._stop = threading.Event()
        self._refresh = threading.Event()
        self._thread: threading.Thread | None = None
        self._twin = False       # a server token with this id was seen before ours was declared
        self._declared = False

    # -- life cycle -----------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> Ownership:
        """Check the id is free, declare the server token and info queryable, read the owners."""
        liveliness = session.liveliness()
        self.session = session
        self._entities.append(liveliness.declare_subscriber(keys.server_pattern(), self._on_server, history=True))
        self._entities.append(liveliness.declare_subscriber(keys.owner_pattern("*"), self._on_owner, history=True))
        self._entities.append(liveliness.declare_subscriber(keys.node_pattern("*"), self._on_node, history=True))
        self._stop.wait(SETTLE_S)  # the tokens already on the network arrive as the subscribers' history
        if self._twin:
            self.close()
            raise ServerIdTaken(f"server id {self.server_id!r} is already used by another server on this zenoh "
                                f"network; give each server its own --server-id")
        self._declared = True
        self._entities.append(liveliness.declare_token(keys.server(self.server_id)))
        self._entities.append(session.declare_queryable(keys.server(self.server_id), self._on_info_query))
        self._thread = threading.Thread(target=self._refresher, name="bodycap-directory", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._refresh.set()
        if self._thread is not None:
            self._thread.join(timeout=QUERY_TIMEOUT_S + 2.0)
        with self._lock:
            tokens = [t for t in self._owned.values() if t is not None]
            self._owned.clear()
        for ent in [*tokens, *self._entities]:
            try:
                ent.undeclare()
            except Exception:  # the session may already be closed
                pass
        self._entities.clear()

    # -- claiming (ingest threads, through the registry) ----------------------------------------
    def owns(self, suit: str) -> bool:
        """Whether this server may fuse ``suit`` now: it owns it, or claims it as nobody does."""
        if suit in self._owned:
            return True
        session = self.session
        with self._lock:
            if suit in self._owned:
                return True
            others = self._others.get(suit)
            if others:
                if suit not in self._standby:
                    self._standby.add(suit)
                    log.warning("suit %s is owned by server %s: this server (%s) stands by and does not "
                                "fuse, publish or record it", suit, ", ".join(sorted(others)), self.server_id)
                return False
            token = session.liveliness().declare_token(keys.owner(suit, self.server_id)) \
                if session is not None else None
            self._owned[suit] = token
            if suit in self._standby:
                self._standby.discard(suit)
                self.takeovers += 1
                log.warning("suit %s: its owner's token went; server %s takes it over", suit, self.server_id)
        return True

    def standby(self) -> dict[str, list[str]]:
        """Suits this server stands by for → the servers owning them."""
        with self._lock:
            return {s: sorted(self._others.get(s, ())) for s in sorted(self._standby)}

    def owned(self) -> list[str]:
        with self._lock:
            return sorted(self._owned)

    # -- zenoh callbacks ------------------------------------------------------------------------
    def _on_owner(self, sample) -> None:
        try:
            import zenoh

            self._owner_token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception:  # never raise into zenoh
            log.exception("owner token %s", sample.key_expr)

    def _owner_token(self, key: str, alive: bool) -> None:
        parts = key.split("/")
        if len(parts) != 4 or parts[2] != "owner" or not keys.NAME_RE.match(parts[1]) \
                or not keys.NAME_RE.match(parts[3]):
            return
        suit, holder = parts[1], parts[3]
        if holder == self.server_id:
            return
        lost = None
        with self._lock:
            if alive:
                self._others.setdefault(suit, set()).add(holder)
                if suit in self._owned and holder < self.server_id:  # the tie-break: lowest id keeps it
                    lost = self._owned.pop(suit)
                    self._standby.add(suit)
                    self.yielded += 1
            else:
                held = self._others.get(suit)
                if held is not None:
                    held.discard(holder)
                    if not held:
                        del self._others[suit]
        if lost is not None:
            log.warning("suit %s claimed at the same time by server %s: the lower id keeps it, server %s "
                        "stands by", suit, holder, self.server_id)
            try:
                lost.undeclare()
            except Exception:  # the session may be closing
                pass
            if self.on_lost is not None:
                self.on_lost(suit)

    def _on_node(self, sample) -> None:
        try:
            import zenoh

            suit, kind, segment = keys.parse(str(sample.key_expr))
            if kind != "node" or segment is None:
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._nodes.setdefault(suit, set()).add(segment)
                else:
                    held = self._nodes.get(suit)
                    if held is not None:
                        held.discard(segment)
                        if not held:
                            del self._nodes[suit]
        except ValueError:
            return
        except Exception:  # never raise into zenoh
            log.exception("node token %s", sample.key_expr)

    def _on_server(self, sample) -> None:
        try:
            import zenoh

            server = str(sample.key_expr).rsplit("/", 1)[-1]
            if server == self.server_id:
                if not self._declared and sample.kind == zenoh.SampleKind.PUT:
                    self._twin = True
                return
            if not keys.NAME_RE.match(server):
                return
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    self._servers.add(server)
                else:
                    self._servers.discard(server)
                    self._info.pop(server, None)
            self._refresh.set()
        except Exception:  # never raise into zenoh
            log.exception("server token %s", sample.key_expr)

    def info(self) -> dict:
        """What this server answers on ``bodycap/@servers/<id>``."""
        with self._lock:
            return {"server_id": self.server_id, "api_url": self.api_url, "suits": sorted(self._owned),
                    "standby": sorted(self._standby)}

    def _on_info_query(self, query) -> None:
        try:
            query.reply(keys.server(self.server_id), json.dumps(self.info()).encode())
        except Exception:  # never raise into zenoh
            log.exception("info query %s", query.key_expr)

    def _refresher(self) -> None:
        while not self._stop.is_set():
            self._refresh.wait(REFRESH_S)
            self._refresh.clear()
            if self._stop.is_set() or self.session is None:
                return
            try:
                found = {}
                for reply in self.session.get(keys.server_pattern(), timeout=QUERY_TIMEOUT_S):
                    if reply.ok is None:
                        continue
                    doc = json.loads(reply.ok.payload.to_bytes())
                    if isinstance(doc, dict) and doc.get("server_id") != self.server_id:
                        found[str(doc.get("server_id"))] = doc
                with self._lock:
                    self._info = {k: v for k, v in found.items() if k in self._servers}
            except Exception as err:  # the session closing, a bad answer: try again later
                if not self._stop.is_set():
                    log.debug("directory refresh failed: %s", err)

    # -- the directory --------------------------------------------------------------------------
    def directory(self, local_suits: list[str] | None = None) -> Directory:
        """Every server and suit seen (``local_suits``: those this server holds state for)."""
        with self._lock:
            owned = set(self._owned) | (set(local_suits or ()) if self.session is None else set())
            me = DirectoryServer(server_id=self.server_id, api_url=self.api_url, suits=sorted(owned),
                                 standby=sorted(self._standby), this=True)
            servers = {self.server_id: me}
            for sid in sorted(self._servers | set(self._info)):
                doc = self._info.get(sid, {})
                servers[sid] = DirectoryServer(
                    server_id=sid, api_url=doc.get("api_url"),
                    suits=sorted(s for s, holders in self._others.items() if sid in holders),
                    standby=sorted(doc.get("standby") or ()))
            names = owned | set(self._others) | set(self._nodes) | self._standby
            suits = []
            for suit in sorted(names):
                holders = sorted(self._others.get(suit, ()))
                owner = self.server_id if suit in owned else (holders[0] if holders else None)
                waiting = sorted(s.server_id for s in servers.values() if suit in s.standby)
                suits.append(DirectorySuit(
                    suit=suit, state="owned" if owner else "unowned", owner=owner,
                    owner_url=servers[owner].api_url if owner in servers else None,
                    nodes=sorted(self._nodes.get(suit, ())), standby=waiting))
        return Directory(server_id=self.server_id, servers=list(servers.values()), suits=suits)
