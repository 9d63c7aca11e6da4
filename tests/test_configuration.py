"""``bodycap serve`` settings: command line > ``BODYCAP_*`` environment > ``--config`` TOML file >
defaults, through the real argument parser; clear errors for unknown keys and wrong types; and
``docs/configuration.md`` equal to its rendering from the settings model."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from server.cli import build_parser
from server.commands import settings

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch):
    import os

    for name in list(os.environ):
        if name.upper().startswith(settings.ENV_PREFIX):
            monkeypatch.delenv(name)


def resolved(*argv: str):
    args = build_parser().parse_args(["serve", *argv])
    settings.resolve(args, settings.serve_model(), args.config)
    return args


def write(tmp_path: Path, text: str) -> str:
    path = tmp_path / "server.toml"
    path.write_text(text)
    return str(path)


def test_defaults_are_the_option_defaults():
    args = resolved()
    assert (args.rate, args.suits, args.http, args.no_record, args.suit_preset) == (100.0, "*", "127.0.0.1:8000",
                                                                                    False, [])
    assert (args.zenoh_listen, args.allow_suit, args.stale_after) == (None, None, 0.5)


def test_command_line_over_environment_over_file_over_default(tmp_path, monkeypatch):
    config = write(tmp_path, 'rate = 50.0\nframe_delay = 0.02\nheight = 1.6\nsuits = "file-$*"\n')
    monkeypatch.setenv("BODYCAP_RATE", "60")
    monkeypatch.setenv("BODYCAP_FRAME_DELAY", "0.05")
    args = resolved("--config", config, "--rate", "70")
    assert args.rate == 70.0            # command line
    assert args.frame_delay == 0.05     # environment (over the file)
    assert args.height == 1.6           # file (over the default)
    assert args.suits == "file-$*"
    assert args.orientation_rate == 25.0  # default


def test_an_option_given_with_its_default_value_still_wins(tmp_path, monkeypatch):
    monkeypatch.setenv("BODYCAP_RATE", "60")
    assert resolved("--rate", "100").rate == 100.0


def test_bodycap_suits_and_list_variables(monkeypatch):
    monkeypatch.setenv("BODYCAP_SUITS", "lab-a-$*")
    monkeypatch.setenv("BODYCAP_ZENOH_CONNECT", "tcp/127.0.0.1:7450, tcp/127.0.0.1:7451")
    monkeypatch.setenv("BODYCAP_NO_RECORD", "true")
    monkeypatch.setenv("BODYCAP_ALLOW_SUIT", '["lab-a-1"]')
    monkeypatch.setenv("BODYCAP_ADMIN_TOKEN", "not-a-setting")  # read by serve itself: ignored here
    monkeypatch.setenv("BODYCAP_SUIT", "lab")                    # a node's variable: ignored here
    args = resolved()
    assert args.suits == "lab-a-$*"
    assert args.zenoh_connect == ["tcp/127.0.0.1:7450", "tcp/127.0.0.1:7451"]
    assert args.no_record is True and args.allow_suit == ["lab-a-1"]


def test_config_file_named_by_the_environment_and_key_value_tables(tmp_path, monkeypatch):
    monkeypatch.setenv("BODYCAP_CONFIG", write(tmp_path, '[suit_preset]\nbroad = "arm"\n'
                                                         '[filter_param]\nacc_tau = 2.5\nestimate_bias = false\n'))
    args = resolved()
    assert args.suit_preset == ["broad=arm"]
    assert args.filter_param == ["acc_tau=2.5", "estimate_bias=false"]
    from server.commands.serve_options import tuning_config

    assert tuning_config(args)["filter_params"] == {"acc_tau": 2.5, "estimate_bias": False}


def test_unknown_key_names_the_key_and_the_closest_known_one(tmp_path):
    config = write(tmp_path, "frame_dealy = 0.1\n")
    with pytest.raises(settings.SettingsError, match=r"unknown key 'frame_dealy'; did you mean 'frame_delay'\?"):
        resolved("--config", config)


def test_wrong_type_names_the_key_its_source_and_the_type(tmp_path, monkeypatch):
    config = write(tmp_path, 'rate = "fast"\n')
    with pytest.raises(settings.SettingsError) as err:
        resolved("--config", config)
    assert "setting 'rate'" in str(err.value) and f"config file {config}" in str(err.value)
    assert "expected number" in str(err.value) and "'fast'" in str(err.value)
    monkeypatch.setenv("BODYCAP_MAX_SUITS", "many")
    with pytest.raises(settings.SettingsError, match=r"'max_suits' \(environment variable BODYCAP_MAX_SUITS\): "
                                                      r"expected integer"):
        resolved()


def test_invalid_toml_and_missing_file_are_errors(tmp_path):
    with pytest.raises(settings.SettingsError, match="not valid TOML"):
        resolved("--config", write(tmp_path, "rate = = 3\n"))
    with pytest.raises(settings.SettingsError, match="config file not found"):
        resolved("--config", str(tmp_path / "absent.toml"))


def test_serve_exits_2_naming_the_unknown_key(tmp_path):
    config = write(tmp_path, 'sutis = "lab"\n')
    out = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--config", config, "--http", "off"],
                         cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out
    assert "unknown key 'sutis'; did you mean 'suits'?" in out.stderr


def test_every_serve_option_is_a_setting():
    parser = build_parser()
    serve = parser._subparsers._group_actions[0].choices["serve"]
    dests = {a.dest for a in serve._actions if a.option_strings} - settings.NOT_SETTINGS
    assert dests == set(settings.serve_model().model_fields)


def test_configuration_doc_is_the_rendering_of_the_settings_model():
    committed = (REPO / "docs" / "configuration.md").read_text()
    assert committed == settings.render_document(), \
        "docs/configuration.md is stale: python -m server.commands.settings > docs/configuration.md"


def test_the_example_file_of_the_doc_is_valid(tmp_path):
    import re

    (example,) = re.findall(r"```toml\n(.*?)```", settings.render_document(), re.S)
    args = resolved("--config", write(tmp_path, example))
    assert args.suits == "lab-a-$*" and args.suit_preset == ["broad=arm"]


def test_an_empty_variable_counts_as_unset(monkeypatch):
    monkeypatch.setenv("BODYCAP_ZENOH_LISTEN", "")
    monkeypatch.setenv("BODYCAP_RATE", "")
    args = resolved()
    assert args.zenoh_listen is None and args.rate == 100.0


def test_serve_runs_with_settings_from_the_file_and_the_environment(tmp_path):
    import os
    import queue
    import signal
    import socket
    import threading
    import time

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    config = write(tmp_path, f'suits = "from-file-$*"\nhttp = "off"\nno_record = true\nzenoh_listen = ["{endpoint}"]\n')
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("BODYCAP_")}
    env["BODYCAP_SUITS"] = "from-env-$*"  # the environment wins over the file
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--config", config], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    try:
        deadline, seen = time.monotonic() + 30, []
        while time.monotonic() < deadline and not any("serving suits" in line for line in seen):
            try:
                seen.append(lines.get(timeout=0.1))
            except queue.Empty:
                assert proc.poll() is None, "".join(seen)
        assert any(f"serving suits 'from-env-$*' on zenoh {endpoint}" in line for line in seen), "".join(seen)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            code = proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = proc.wait()
    assert code == 0
