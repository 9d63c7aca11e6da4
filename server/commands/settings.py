"""Settings of ``bodycap serve``: command line, ``BODYCAP_*`` environment variables, TOML file.

The settings model is generated from the ``serve`` argument parser (:func:`model_from_parser`),
so every option of ``bodycap serve`` is also a file key and an environment variable, with the
same name, type and default:

- file key: the option's destination, e.g. ``--frame-delay`` → ``frame_delay``;
- environment variable: ``BODYCAP_`` + the key in capitals, e.g. ``BODYCAP_FRAME_DELAY``;
  list options take a comma-separated list (``BODYCAP_ZENOH_CONNECT=tcp/a:7447,tcp/b:7447``)
  or a JSON list.

Precedence, highest first: options given on the command line, environment variables, the file
of ``--config FILE`` (or ``BODYCAP_CONFIG``), the defaults.  The serve parser's own defaults
are deferred (:func:`defer_defaults`) so that an option left off the command line falls through
to the environment and the file.  Unknown file keys are an error naming the key (with the
closest known key); a value of the wrong type is an error naming the key, where it came from and
the expected type (:class:`SettingsError`).

``docs/configuration.md`` is :func:`render_document` of the serve model (regenerate it with
``python -m server.commands.settings > docs/configuration.md``; a test compares the two).
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import tomllib
import types
from contextvars import ContextVar
from functools import cache
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BeforeValidator, Field, ValidationError, create_model
from pydantic_settings import BaseSettings, NoDecode, PydanticBaseSettingsSource, SettingsConfigDict

ENV_PREFIX = "BODYCAP_"
CONFIG_ENV = ENV_PREFIX + "CONFIG"
NOT_SETTINGS = frozenset({"help", "config"})  # parser destinations that are no settings
# read by serve from the environment only (secrets and paths of the web viewer): documented
ENV_ONLY = {
    "BODYCAP_ADMIN_TOKEN": "token required for every change through the API (none: changes are refused)",
    "BODYCAP_READ_TOKEN": "when set, reads and streams need this token (or the admin token) too",
    "BODYCAP_WEB_DIR": "directory of a web viewer built elsewhere (`make web`)",
}

_file_data: ContextVar[dict[str, Any]] = ContextVar("bodycap_settings_file", default={})


class SettingsError(ValueError):
    """An invalid configuration: the message names the key, its source and what was expected."""


def _split_list(value: Any) -> Any:
    """A list setting from the environment or a file: ``"a,b"``, ``'["a","b"]'``, a list, a table."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            try:
                return json.loads(text)
            except json.JSONDecodeError as err:
                raise ValueError(f"not a JSON list: {err}") from None
        return [item.strip() for item in text.split(",") if item.strip()]
    if isinstance(value, dict):  # a TOML table for KEY=VALUE options, e.g. [suit_preset] broad = "arm"
        return [f"{k}={json.dumps(v) if isinstance(v, bool) else v}" for k, v in value.items()]
    return value


class _FileSource(PydanticBaseSettingsSource):
    """The values of the TOML file being loaded (set by :func:`resolve` for one validation)."""

    def get_field_value(self, field, field_name):
        data = _file_data.get()
        return data.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_file_data.get())


class _Base(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, case_sensitive=False, extra="forbid",
                                      env_ignore_empty=True)

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings, env_settings, dotenv_settings,
                                   file_secret_settings):
        # command line (passed as init values) > environment > file > defaults
        return init_settings, env_settings, _FileSource(settings_cls)


def _flag(action: argparse.Action) -> str:
    return max(action.option_strings, key=len)


def _annotation(action: argparse.Action) -> Any:
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return bool
    item = action.type if action.type in (int, float) else str
    if action.choices:
        item = Literal[tuple(action.choices)]
    if isinstance(action, argparse._AppendAction):
        base = list[item]
        if action.default is None:
            base = base | None
        return Annotated[base, NoDecode, BeforeValidator(_split_list)]
    return item | None if action.default is None else item


def model_from_parser(parser: argparse.ArgumentParser, name: str = "Settings") -> type[BaseSettings]:
    """A settings model with one field per option of ``parser`` (same name, type, default, help)."""
    fields: dict[str, Any] = {}
    for action in parser._actions:
        if action.dest in NOT_SETTINGS or not action.option_strings or action.default is argparse.SUPPRESS:
            continue
        default = action.default
        if isinstance(default, list):
            default = list(default)
            field = Field(default_factory=lambda d=default: list(d), description=action.help or "",
                          json_schema_extra={"cli": _flag(action)})
        else:
            field = Field(default=default, description=action.help or "",
                          json_schema_extra={"cli": _flag(action)})
        fields[action.dest] = (_annotation(action), field)
    return create_model(name, __base__=_Base, **fields)


def defer_defaults(parser: argparse.ArgumentParser) -> None:
    """Options left off the command line stay absent from the namespace (:func:`resolve` fills them)."""
    for action in parser._actions:
        if action.dest not in NOT_SETTINGS and action.option_strings:
            action.default = argparse.SUPPRESS


@cache
def serve_model() -> type[BaseSettings]:
    """The settings model of ``bodycap serve``."""
    from server.commands.serve_options import add_server_arguments

    parser = argparse.ArgumentParser(add_help=False)
    add_server_arguments(parser)
    return model_from_parser(parser, "ServeSettings")


def env_var(key: str) -> str:
    return ENV_PREFIX + key.upper()


def load_file(path: str | os.PathLike, model: type[BaseSettings]) -> dict[str, Any]:
    """The keys of a TOML settings file, checked against ``model`` (SettingsError otherwise)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise SettingsError(f"config file not found: {path}") from None
    except OSError as err:
        raise SettingsError(f"cannot read config file {path}: {err.strerror}") from None
    except tomllib.TOMLDecodeError as err:
        raise SettingsError(f"config file {path} is not valid TOML: {err}") from None
    known = list(model.model_fields)
    for key in data:
        if key not in model.model_fields:
            close = difflib.get_close_matches(key.replace("-", "_").lower(), known, n=1, cutoff=0.6)
            hint = f"; did you mean '{close[0]}'?" if close else f"; known keys: {', '.join(known)}"
            raise SettingsError(f"config file {path}: unknown key '{key}'{hint}")
    return data


def type_name(annotation: Any) -> str:
    """How a field's type reads in messages and in docs/configuration.md."""
    if get_origin(annotation) is Annotated:
        annotation = get_args(annotation)[0]
    if get_origin(annotation) in (Union, types.UnionType):
        inner = [a for a in get_args(annotation) if a is not type(None)]
        return type_name(inner[0]) if len(inner) == 1 else " or ".join(map(type_name, inner))
    if get_origin(annotation) is Literal:
        return "one of " + ", ".join(f"'{a}'" for a in get_args(annotation))
    if get_origin(annotation) is list:
        return f"list of {type_name(get_args(annotation)[0])}s"
    return {bool: "boolean", int: "integer", float: "number", str: "string"}.get(annotation, str(annotation))


def resolve(args: argparse.Namespace, model: type[BaseSettings], config_file: str | None = None) -> BaseSettings:
    """Settings from the given options (``args``), the environment, the file and the defaults.

    Every field is set on ``args`` too, so code reading the namespace sees the resolved values.
    """
    cli = {k: getattr(args, k) for k in model.model_fields if hasattr(args, k)}
    config_file = config_file or os.environ.get(CONFIG_ENV) or None
    data = load_file(config_file, model) if config_file else {}
    token = _file_data.set(data)
    try:
        settings = model(**cli)
    except ValidationError as err:
        raise SettingsError(_explain(err, model, cli, data, config_file)) from None
    finally:
        _file_data.reset(token)
    for key, value in settings.model_dump().items():
        setattr(args, key, value)
    return settings


def _explain(err: ValidationError, model, cli: dict, data: dict, config_file: str | None) -> str:
    lines = []
    for e in err.errors():
        key = str(e["loc"][0]) if e["loc"] else "?"
        field = model.model_fields.get(key)
        if field is None:
            lines.append(f"unknown setting '{key}'")
            continue
        if key in cli:
            source = f"option {field.json_schema_extra['cli']}"
        elif any(k.upper() == env_var(key) for k in os.environ):
            source = f"environment variable {env_var(key)}"
        elif key in data:
            source = f"config file {config_file}"
        else:
            source = "default"
        lines.append(f"setting '{key}' ({source}): expected {type_name(field.annotation)}, "
                     f"got {e.get('input')!r} ({e['msg']})")
    return "; ".join(lines)


def render_table(model: type[BaseSettings]) -> str:
    """The Markdown table of every setting: key, env var, CLI flag, type, default, description."""
    rows = ["| key | environment variable | option | type | default | description |",
            "|---|---|---|---|---|---|"]
    for key, field in model.model_fields.items():
        default = field.get_default(call_default_factory=True)
        shown = "—" if default is None or default == [] else f"`{json.dumps(default) if isinstance(default, bool) else default}`"
        description = " ".join((field.description or "").split()).replace("|", "\\|")
        rows.append(f"| `{key}` | `{env_var(key)}` | `{field.json_schema_extra['cli']}` | "
                    f"{type_name(field.annotation)} | {shown} | {description} |")
    return "\n".join(rows) + "\n"


def render_document() -> str:
    """The whole of ``docs/configuration.md``."""
    env_only = "\n".join(f"| `{name}` | {text} |" for name, text in ENV_ONLY.items())
    return f"""# Configuration of `bodycap serve`

<!-- generated by `python -m server.commands.settings > docs/configuration.md` from the settings
model of server/commands/settings.py; tests/test_configuration.py checks that it is current -->

Every option of `bodycap serve` can also be set in a TOML file (`bodycap serve --config FILE`, or
the file named by `{CONFIG_ENV}`) and by an environment variable.  Precedence, highest first:

1. options on the command line;
2. `BODYCAP_*` environment variables;
3. the configuration file;
4. the defaults below.

File keys are the names in the first column, at the top level of the file.  Options taking
`KEY=VALUE` (`suit_preset`, `filter_param`) may be written as a list of strings or as a table:

```toml
# /etc/bodycap/server.toml
suits = "lab-a-$*"
http = "0.0.0.0:8000"
sessions = "/var/lib/bodycap/sessions"
zenoh_config = "/etc/bodycap/server-peer.json5"
stale_after = 0.5

[suit_preset]
broad = "arm"
```

Environment variables take the same values as the options; a list is comma-separated
(`BODYCAP_ZENOH_CONNECT=tcp/192.0.2.1:7447,tcp/192.0.2.2:7447`) or a JSON list; a boolean is
`true`/`false` (or `1`/`0`, `yes`/`no`); an empty variable counts as unset.  Relative paths are
relative to the working directory, not to the file.  An unknown key in the file is an error
naming the key and the closest known key; a value of the wrong type is an error naming the key, where the value came from, and the
type expected.  `bodycap serve` then exits with status 2 before opening anything.  Environment
variables that match no key are ignored (other `BODYCAP_*` variables belong to other commands).
The values' ranges (positive rates, `HOST:PORT`, known presets) are checked as for the options.

## Settings

{render_table(serve_model())}
## Read from the environment only

| variable | meaning |
|---|---|
{env_only}

Keep tokens out of command lines (visible in `ps`) and out of world-readable files: under systemd
they come from an `EnvironmentFile` of mode 0640 (`deploy/README.md`).
"""


if __name__ == "__main__":
    print(render_document(), end="")
