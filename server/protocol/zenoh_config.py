"""The one place where bodycap builds zenoh configurations.

Every command that opens a zenoh session (``serve``, ``demo``, ``node``, benchmarks, tests)
takes the same options, added by :func:`add_arguments`:

- ``--zenoh-listen ENDPOINT`` (repeatable): endpoints this process listens on;
- ``--zenoh-connect ENDPOINT`` (repeatable): endpoints this process connects to;
- ``--zenoh-config FILE``: a zenoh JSON5 configuration file, loaded first; the two options
  above then replace its ``listen``/``connect`` endpoints when given.

Defaults (the embedded single-machine set-up of docs/design.md): peer mode, multicast scouting off;
the server listens on ``tcp/127.0.0.1:7447``; nodes and clients connect there.  A config file
keeps whatever mode and scouting it sets.

This module only builds configurations: it must never open a session, and never import
anything of the runtime or the API.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

Role = Literal["server", "node", "client"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--zenoh-listen``, ``--zenoh-connect`` and ``--zenoh-config`` to ``parser``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to listen on (repeatable; server default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to connect to (repeatable; node/client default {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--zenoh-config", default=None, metavar="FILE",
        help="zenoh JSON5 configuration file (listen/connect options above override its endpoints)",
    )


def build_config(
    role: Role,
    *,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A zenoh configuration for a process of ``role``.

    ``listen``/``connect`` of ``None`` mean "the default for this role" (server: listen on
    :data:`DEFAULT_ENDPOINT`; node/client: connect to it); an empty list means "none".
    Raises ValueError with a message naming the problem for an unreadable config file or a
    malformed endpoint.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ValueError(f"zenoh config file not found: {path}")
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error type with the parser message
            raise ValueError(f"invalid zenoh config file {path}: {exc}") from exc
    else:
        config = zenoh.Config()
        _insert(config, "mode", "peer")
        _insert(config, "scouting/multicast/enabled", False)
        if listen is None and role == "server":
            listen = [DEFAULT_ENDPOINT]
        if connect is None and role != "server":
            connect = [DEFAULT_ENDPOINT]
        if listen is None:
            listen = []  # a node must not grab the server's port by zenoh's own default
        if connect is None:
            connect = []
    if listen is not None:
        _insert(config, "listen/endpoints", [_check_endpoint(e) for e in listen])
    if connect is not None:
        _insert(config, "connect/endpoints", [_check_endpoint(e) for e in connect])
    return config


def from_args(args: argparse.Namespace, role: Role) -> zenoh.Config:
    """:func:`build_config` from the options added by :func:`add_arguments`."""
    return build_config(
        role,
        listen=getattr(args, "zenoh_listen", None),
        connect=getattr(args, "zenoh_connect", None),
        config_file=getattr(args, "zenoh_config", None),
    )


def _check_endpoint(endpoint: str) -> str:
    if not isinstance(endpoint, str) or "/" not in endpoint or endpoint.startswith("/"):
        raise ValueError(
            f"invalid zenoh endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, e.g. {DEFAULT_ENDPOINT}"
        )
    return endpoint


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ValueError(f"invalid zenoh setting {key}={value!r}: {exc}") from exc
