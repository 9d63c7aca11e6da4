"""The ``bodycap`` command line: the composition root.

Each sub-command lives in its own module, which exposes ``register(subparsers)``; this file
only lists them.  Modules are imported lazily so one broken or heavy command never stops the
others from starting.  This is the only module of ``server`` allowed to import ``api``
(through the command modules it loads).
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys

# (module, help) — each module defines register(subparsers) adding its own sub-parser(s)
COMMAND_MODULES: list[str] = [
    "server.commands.serve",
    "server.commands.router",
    "server.commands.node",
    "server.commands.demo",
    "server.commands.bench",
    "server.commands.sessions",
    "server.commands.replay",
    "server.commands.reprocess",
    "server.commands.analyze",
    "server.commands.export",
    "server.commands.magcal",
    "server.commands.body",
]


_MARKUP = re.compile(r":(?:func|class|mod|meth|data):`~?([^`]+)`|``([^`]*)``")


def plain_text(text: str) -> str:
    """Docstring markup (``code``, :func:`name`) as plain text for a terminal."""
    return _MARKUP.sub(lambda m: m.group(1) or m.group(2), text)


class PlainParser(argparse.ArgumentParser):
    """An argument parser whose help shows docstring markup as plain text (sub-parsers too:
    ``add_subparsers`` makes them of the parser's own class)."""

    def format_help(self) -> str:
        return plain_text(super().format_help())

    def format_usage(self) -> str:
        return plain_text(super().format_usage())


def build_parser() -> argparse.ArgumentParser:
    parser = PlainParser(
        prog="bodycap", description="Inertial body-capture server (two-stage EKF per segment)."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
