"""The command line: plain help texts, and the demo telling the address it serves."""

import argparse

from server.cli import build_parser, plain_text


def _parsers(parser: argparse.ArgumentParser, path=("bodycap",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, path + (name,))


def test_plain_text_removes_markup():
    assert plain_text("runs ``bodycap node sim`` via :func:`run_server` and :class:`~a.B`") == \
        "runs bodycap node sim via run_server and a.B"


def test_no_help_text_shows_docstring_markup():
    parsers = list(_parsers(build_parser()))
    assert len(parsers) > 10  # every command and the node sub-commands
    for path, parser in parsers:
        text = parser.format_help()
        assert "``" not in text and ":func:`" not in text and ":class:`" not in text, " ".join(path)


def test_the_demo_names_the_address_it_really_serves():
    from server.commands.demo import viewer_hint

    assert viewer_hint("127.0.0.1:38000") == "open http://127.0.0.1:38000"
    assert viewer_hint("0.0.0.0:8001") == "open http://127.0.0.1:8001"
    assert viewer_hint("off") == "the HTTP API is off (--http off)"
    assert "printed above" in viewer_hint("127.0.0.1:0")
