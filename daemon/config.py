"""The settings of ``motiond serve``: one table, four sources.

Every setting is one row of :data:`SETTINGS`. A value comes from, lowest
precedence first: the default, the TOML file (``--config`` or
``$MOTIOND_CONFIG``; top-level keys named like the settings, no table), the
environment (``MOTIOND_`` + the name upper-cased), then the command-line flag
(``--name-with-dashes``). :func:`load_config` merges them into a frozen
:class:`DaemonConfig`; the reference is ``docs/configuration.md``, which a test
keeps equal to this table.
"""

from __future__ import annotations

import argparse
import difflib
import math
import re
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from motiond.errors import ConfigError

__all__ = [
    "CONFIG_ENV",
    "ENV_PREFIX",
    "SETTINGS",
    "DaemonConfig",
    "Setting",
    "add_arguments",
    "config_from_args",
    "env_var",
    "flag",
    "format_default",
    "load_config",
    "parse_host_port",
]

ENV_PREFIX: Final = "MOTIOND_"
#: Environment variable naming the TOML file when ``--config`` is not given.
CONFIG_ENV: Final = "MOTIOND_CONFIG"

_ZMQ_ENDPOINT = re.compile(r"^(tcp|ipc|inproc|ws|wss)://.+$")
_TCP_PORT = re.compile(r":(\*|\d{1,5})$")


def parse_host_port(text: str) -> tuple[str, int]:
    """Split ``"HOST:PORT"`` (``"[::1]:9108"`` for IPv6) into host and port.

    Raises
    ------
    ValueError
        If there is no ``:PORT`` or the port is not 0..65535.
    """
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"expected HOST:PORT with a port 0..65535, got {text!r}")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    return host, int(port)


def _check_endpoint(value: str, *, empty: bool) -> str | None:
    if value == "" and empty:
        return None
    if not _ZMQ_ENDPOINT.match(value):
        return "a ZeroMQ endpoint like tcp://127.0.0.1:5555 or ipc:///run/motiond/ingest"
    if value.startswith("tcp://") and not _TCP_PORT.search(value):
        return "a tcp:// endpoint with a port, like tcp://127.0.0.1:5555"
    return None


def _check_endpoints(values: list[str]) -> str | None:
    for value in values:
        problem = _check_endpoint(value, empty=False)
        if problem:
            return f"{problem} in each list item"
    return None


def _check_ingest_url(value: str) -> str | None:
    if value == "":
        return None
    from motiond.daemon.kafka import parse_kafka_url

    try:
        parse_kafka_url(value, need_group=True)
    except ConfigError as err:
        return f"kafka://HOST:PORT/TOPIC?group=NAME, or empty ({err})"
    return None


def _check_http(value: str) -> str | None:
    if value == "":
        return None
    try:
        parse_host_port(value)
    except ValueError:
        return "HOST:PORT (port 0..65535), like 127.0.0.1:9108, or empty to disable"
    return None


@dataclass(frozen=True)
class Setting:
    """One configuration setting.

    Parameters
    ----------
    name : str
        Attribute of :class:`DaemonConfig` and TOML key; the environment
        variable and flag derive from it.
    type : type
        ``str``, ``int``, ``float``, ``bool`` or ``list`` (of str).
    default : Any
        Value when no source sets it; None for "not set" (``window_seconds``:
        the bundle's).
    help : str
        One line for ``--help`` and the docs.
    choices : tuple of str, optional
        The allowed values of a ``str`` setting.
    minimum, exclusive_minimum : float, optional
        Bounds of a number.
    required : bool
        Whether some source must set it.
    check : callable value -> str or None, optional
        Further validation: returns what was expected when the value is bad.
    """

    name: str
    type: type
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    minimum: float | None = None
    exclusive_minimum: float | None = None
    required: bool = False
    check: Callable[[Any], str | None] | None = None

    @property
    def nullable(self) -> bool:
        """Whether None ("not set") is a valid value."""
        return self.default is None and not self.required


def env_var(setting: Setting) -> str:
    """``MOTIOND_`` + the name upper-cased."""
    return ENV_PREFIX + setting.name.upper()


def flag(setting: Setting) -> str:
    """``--`` + the name with dashes."""
    return "--" + setting.name.replace("_", "-")


SETTINGS: Final[tuple[Setting, ...]] = (
    Setting("model", str, None, "model bundle directory", required=True),
    Setting(
        "ingest_bind",
        str,
        "tcp://127.0.0.1:5555",
        "endpoint the PULL socket binds for producers that PUSH; empty disables",
        check=lambda v: _check_endpoint(v, empty=True),
    ),
    Setting(
        "ingest_connect",
        list,
        [],
        "endpoints of producers' PUB sockets a SUB socket connects to",
        check=_check_endpoints,
    ),
    Setting(
        "ingest",
        str,
        "",
        "kafka://HOST:PORT/TOPIC?group=NAME: consume a Kafka topic instead (docs/scaling.md)",
        check=_check_ingest_url,
    ),
    Setting(
        "publish_bind",
        str,
        "tcp://127.0.0.1:5556",
        "endpoint the PUB socket binds for predictions, errors and status",
        check=lambda v: _check_endpoint(v, empty=False),
    ),
    Setting(
        "http_bind",
        str,
        "127.0.0.1:9108",
        "HOST:PORT of the /metrics, /healthz and /readyz server; empty disables",
        check=_check_http,
    ),
    Setting("intra_op_threads", int, 1, "onnxruntime intra-op threads", minimum=1),
    Setting(
        "window_seconds",
        float,
        None,
        "window length in seconds; must be the bundle's",
        exclusive_minimum=0,
    ),
    Setting(
        "hop_seconds",
        float,
        None,
        "seconds between a stream's windows",
        exclusive_minimum=0,
    ),
    Setting(
        "label_rule",
        str,
        None,
        "the published-label rule: majority, hysteresis or forward (unset: the bundle's)",
        choices=("majority", "hysteresis", "forward"),
    ),
    Setting(
        "smoothing_windows",
        int,
        None,
        "majority rule: publish the majority label of a stream's last k windows (1: off)",
        minimum=1,
    ),
    Setting(
        "hysteresis_margin",
        float,
        None,
        "hysteresis rule: the lead (log-score) a new label needs",
        minimum=0,
    ),
    Setting(
        "hysteresis_windows",
        int,
        None,
        "hysteresis rule: in how many windows in a row a new label must lead",
        minimum=1,
    ),
    Setting(
        "switch_cost",
        float,
        None,
        "forward rule: the log-score a change of label costs",
        minimum=0,
    ),
    Setting(
        "onset_margin",
        float,
        None,
        "the lead (log-score) of the window that opens a stream's first label "
        "(0: the first window's label; unset: the bundle's)",
        minimum=0,
    ),
    Setting(
        "publish_mode",
        str,
        "every",
        "every: publish every window; change: only when a stream's label changes",
        choices=("every", "change"),
    ),
    Setting("top_k", int, 3, "nearest classes listed in each prediction", minimum=1),
    Setting(
        "rejection",
        bool,
        True,
        "label windows beyond the bundle's per-class distance threshold 'unknown'",
    ),
    Setting(
        "stream_ttl_seconds",
        float,
        60.0,
        "forget a stream after this long without a message",
        exclusive_minimum=0,
    ),
    Setting(
        "max_streams",
        int,
        10000,
        "most streams at once; new streams beyond it are refused",
        minimum=1,
    ),
    Setting(
        "max_message_bytes",
        int,
        1048576,
        "largest ingest message (ZMQ_MAXMSGSIZE: a peer sending more is disconnected)",
        minimum=64,
    ),
    Setting(
        "shard_count",
        int,
        1,
        "daemons sharing the streams by CRC-32 of the stream id (docs/protocol.md)",
        minimum=1,
    ),
    Setting(
        "shard_index",
        int,
        0,
        "which of them this daemon is (0 .. shard_count - 1); other streams are refused",
        minimum=0,
    ),
    Setting("max_frames_per_message", int, 256, "most frames in one ingest message", minimum=1),
    Setting("batch_max_frames", int, 4096, "most frames per onnxruntime call", minimum=1),
    Setting(
        "rcvhwm", int, 10000, "receive high-water mark of ingest sockets (messages)", minimum=0
    ),
    Setting(
        "sndhwm", int, 10000, "send high-water mark of the PUB socket, per subscriber", minimum=0
    ),
    Setting(
        "linger_ms", int, 1000, "how long closing a socket may wait for unsent messages", minimum=0
    ),
    Setting(
        "drain_seconds",
        float,
        5.0,
        "on shutdown, how long to keep classifying input already received",
        minimum=0,
    ),
    Setting(
        "status_interval_seconds",
        float,
        5.0,
        "seconds between two status/ heartbeats for late subscribers; 0 turns them off",
        minimum=0,
    ),
    Setting(
        "curve_secret_key",
        str,
        "",
        "server certificate with the secret key (zmq.auth format); enables CURVE",
    ),
    Setting(
        "curve_allow_dir",
        str,
        "",
        "directory of allowed client public keys (*.key); required with CURVE",
    ),
    Setting(
        "log_level", str, "info", "log threshold", choices=("debug", "info", "warning", "error")
    ),
    Setting(
        "log_format", str, "json", "log lines as JSON objects or text", choices=("json", "text")
    ),
)
_BY_NAME: Final = {s.name: s for s in SETTINGS}


@dataclass(frozen=True)
class DaemonConfig:
    """The merged settings of one daemon run: one attribute per :data:`SETTINGS` row."""

    model: str
    ingest_bind: str
    ingest_connect: tuple[str, ...]
    ingest: str
    publish_bind: str
    http_bind: str
    intra_op_threads: int
    window_seconds: float | None
    hop_seconds: float | None
    label_rule: str | None
    smoothing_windows: int | None
    hysteresis_margin: float | None
    hysteresis_windows: int | None
    switch_cost: float | None
    onset_margin: float | None
    publish_mode: str
    top_k: int
    rejection: bool
    stream_ttl_seconds: float
    max_streams: int
    max_message_bytes: int
    shard_count: int
    shard_index: int
    max_frames_per_message: int
    batch_max_frames: int
    rcvhwm: int
    sndhwm: int
    linger_ms: int
    drain_seconds: float
    status_interval_seconds: float
    curve_secret_key: str
    curve_allow_dir: str
    log_level: str
    log_format: str

    @property
    def curve(self) -> bool:
        """Whether CURVE encryption and the client allow-list are on."""
        return bool(self.curve_secret_key)


def format_default(setting: Setting) -> str:
    """The default as the docs show it (TOML syntax; ``(required)``, ``(bundle's)``)."""
    if setting.required:
        return "(required)"
    value = setting.default
    if value is None:
        return "(bundle's)"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(f'"{v}"' for v in value) + "]"
    return str(value)


def _expected(setting: Setting) -> str:
    kind = {
        str: "a string",
        int: "an integer",
        float: "a number",
        bool: "true or false",
        list: "a list of strings",
    }[setting.type]
    if setting.choices:
        kind = "one of " + ", ".join(repr(c) for c in setting.choices)
    if setting.minimum is not None:
        kind += f" >= {setting.minimum:g}"
    if setting.exclusive_minimum is not None:
        kind += f" > {setting.exclusive_minimum:g}"
    if setting.nullable:
        kind += " (or empty for the default)"
    return kind


class _Source:
    """Where a value came from, for error messages."""

    def __init__(self, kind: str, where: str) -> None:
        self.kind = kind  # "file", "env", "flag" or "default"
        self.where = where

    def __str__(self) -> str:
        return self.where


def _bad(setting: Setting, source: _Source, value: Any, expected: str | None = None) -> ConfigError:
    shown = repr(value)
    if len(shown) > 80:
        shown = shown[:77] + "..."
    return ConfigError(
        f"setting {setting.name} ({source}): expected {expected or _expected(setting)}, "
        f"got {shown}; see docs/configuration.md"
    )


_TRUE = frozenset({"1", "true", "yes", "on"})
_FALSE = frozenset({"0", "false", "no", "off"})


def _from_text(setting: Setting, text: str, source: _Source) -> Any:
    """Parse an environment or flag string."""
    stripped = text.strip()
    if setting.nullable and stripped == "":
        return None
    kind = setting.type
    if kind is str:
        return text
    if kind is list:
        return [part.strip() for part in text.split(",") if part.strip()]
    if kind is bool:
        low = stripped.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise _bad(setting, source, text, "true/false, yes/no, on/off or 1/0")
    try:
        return int(stripped) if kind is int else float(stripped)
    except ValueError:
        raise _bad(setting, source, text) from None


def _from_value(setting: Setting, value: Any, source: _Source) -> Any:
    """Check a typed value (TOML, or a flag passed as a Python value)."""
    kind = setting.type
    if value is None and setting.nullable:
        return None
    if isinstance(value, str) and kind is not str and source.kind in ("env", "flag"):
        return _from_text(setting, value, source)
    if kind is list:
        if isinstance(value, list | tuple) and all(isinstance(v, str) for v in value):
            if source.kind == "flag":  # repeated flags, each may hold a comma-separated list
                return [p.strip() for v in value for p in v.split(",") if p.strip()]
            return list(value)
        raise _bad(setting, source, value)
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise _bad(setting, source, value)
    if isinstance(value, bool):  # bool is an int subclass, never a number here
        raise _bad(setting, source, value)
    if kind is int and isinstance(value, int):
        return value
    if kind is float and isinstance(value, int | float):
        return float(value)
    if kind is str and isinstance(value, str):
        return value
    raise _bad(setting, source, value)


def _validate(setting: Setting, value: Any, source: _Source) -> Any:
    if value is None:
        return value
    if setting.type is float and not math.isfinite(value):
        raise _bad(setting, source, value)
    if setting.choices and value not in setting.choices:
        raise _bad(setting, source, value)
    if setting.minimum is not None and value < setting.minimum:
        raise _bad(setting, source, value)
    if setting.exclusive_minimum is not None and value <= setting.exclusive_minimum:
        raise _bad(setting, source, value)
    if setting.check is not None:
        problem = setting.check(value)
        if problem:
            raise _bad(setting, source, value, problem)
    return value


def _read_toml(path: str) -> dict[str, Any]:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(
            f"configuration file {path} does not exist; fix the --config path or ${CONFIG_ENV}"
        ) from None
    except OSError as err:
        raise ConfigError(f"configuration file {path} cannot be read: {err}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"configuration file {path} is not valid TOML: {err}") from None


def _unknown_key(key: str, value: Any, path: str) -> ConfigError:
    close = difflib.get_close_matches(key, list(_BY_NAME), n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    if isinstance(value, dict):
        hint += " (settings are top-level keys: the file has no tables)"
    return ConfigError(f"configuration file {path}: unknown setting {key!r}{hint}")


def load_config(
    toml_path: str | Path | None,
    env: Mapping[str, str],
    cli: Mapping[str, Any],
) -> DaemonConfig:
    """Merge defaults < TOML file < environment < flags into a :class:`DaemonConfig`.

    Parameters
    ----------
    toml_path : str, Path or None
        TOML file with top-level keys named like the settings.
    env : mapping
        The environment (``os.environ``); only ``MOTIOND_<NAME>`` of a
        setting is read. Empty values of unset-able settings mean "default".
    cli : mapping name -> value
        Parsed flags (``vars(args)``); None means "not given", keys that are
        not settings are ignored. Strings are parsed like the environment.

    Raises
    ------
    ConfigError
        Naming the setting and its source, what was expected and what came.
    """
    values: dict[str, Any] = {s.name: s.default for s in SETTINGS}
    origin: dict[str, _Source] = {s.name: _Source("default", "default") for s in SETTINGS}

    def put(setting: Setting, value: Any, source: _Source) -> None:
        values[setting.name] = _validate(setting, _from_value(setting, value, source), source)
        origin[setting.name] = source

    if toml_path is not None:
        path = str(toml_path)
        for key, value in _read_toml(path).items():
            if key not in _BY_NAME:
                raise _unknown_key(key, value, path)
            put(_BY_NAME[key], value, _Source("file", f"file {path}"))
    for setting in SETTINGS:
        name = env_var(setting)
        if name in env:
            source = _Source("env", f"environment variable {name}")
            put(setting, _from_text(setting, env[name], source), source)
    for setting in SETTINGS:
        value = cli.get(setting.name)
        if value is not None:
            put(setting, value, _Source("flag", f"flag {flag(setting)}"))

    for setting in SETTINGS:
        if setting.required and values[setting.name] in (None, ""):
            raise ConfigError(
                f"setting {setting.name} is required: pass {flag(setting)}, set "
                f"{env_var(setting)}, or put {setting.name} = ... in the configuration file"
            )
    if values["ingest"] and origin["ingest_bind"].kind == "default":
        values["ingest_bind"] = ""  # a Kafka replica binds no PULL socket unless told to
    _check_together(values, origin)
    values["ingest_connect"] = tuple(values["ingest_connect"])
    return DaemonConfig(**values)


def _check_together(values: Mapping[str, Any], origin: Mapping[str, _Source]) -> None:
    """Rules across settings."""
    kafka = values["ingest"]
    if kafka and (values["ingest_bind"] or values["ingest_connect"] or values["shard_count"] > 1):
        raise ConfigError(
            f"ingest {kafka[:80]!r} ({origin['ingest']}) is a Kafka topic, whose partitions "
            "share the streams among the replicas: leave ingest_bind and ingest_connect empty "
            f"and shard_count at 1 (now {values['ingest_bind']!r} ({origin['ingest_bind']}), "
            f"{list(values['ingest_connect'])} ({origin['ingest_connect']}), "
            f"{values['shard_count']} ({origin['shard_count']}))"
        )
    if not kafka and not values["ingest_bind"] and not values["ingest_connect"]:
        raise ConfigError(
            f"no ingest: ingest_bind is empty ({origin['ingest_bind']}), ingest_connect "
            "lists no endpoint and ingest names no Kafka topic; set at least one of them"
        )
    window, hop = values["window_seconds"], values["hop_seconds"]
    if window is not None and hop is not None and hop > window:
        raise ConfigError(
            f"hop_seconds {hop} ({origin['hop_seconds']}) is longer than window_seconds "
            f"{window} ({origin['window_seconds']}): frames between windows would never be "
            "classified; use a hop <= the window"
        )
    index, count = values["shard_index"], values["shard_count"]
    if index >= count:
        raise ConfigError(
            f"shard_index {index} ({origin['shard_index']}) is not below shard_count {count} "
            f"({origin['shard_count']}): the shards are numbered 0 .. {count - 1}"
        )
    if count > 1 and values["ingest_connect"]:
        raise ConfigError(
            f"shard_count {count} ({origin['shard_count']}) with ingest_connect "
            f"({origin['ingest_connect']}): a SUB socket receives every stream, so each shard "
            "would refuse the others' messages; with shards, producers PUSH each stream to its "
            "own daemon's ingest_bind"
        )
    key, allow = values["curve_secret_key"], values["curve_allow_dir"]
    if key and not allow:
        raise ConfigError(
            f"curve_secret_key is set ({origin['curve_secret_key']}) but curve_allow_dir is "
            "empty: CURVE needs the directory of allowed client public keys (docs/security.md)"
        )
    if allow and not key:
        raise ConfigError(
            f"curve_allow_dir is set ({origin['curve_allow_dir']}) but curve_secret_key is "
            "empty: the allow-list applies only with CURVE on; set the server's secret key file"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config`` and one flag per setting (all default to None: "not given")."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help=f"TOML file of settings (default: ${CONFIG_ENV}, else none)",
    )
    group = parser.add_argument_group(
        "settings", "each also from $MOTIOND_<NAME> or the --config file; see docs/configuration.md"
    )
    for setting in SETTINGS:
        if setting.required:
            text = f"{setting.help} (required)"
        elif setting.default is None:
            text = f"{setting.help} (default: the bundle's)"
        else:
            text = f"{setting.help} (default: {format_default(setting)})"
        if setting.type is bool:
            group.add_argument(
                flag(setting),
                dest=setting.name,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=text,
            )
        elif setting.type is list:
            group.add_argument(
                flag(setting),
                dest=setting.name,
                action="append",
                default=None,
                metavar="ENDPOINT",
                help=text + "; repeat or separate with commas",
            )
        else:
            metavar = "{" + ",".join(setting.choices) + "}" if setting.choices else None
            group.add_argument(
                flag(setting), dest=setting.name, default=None, metavar=metavar, help=text
            )


def config_from_args(args: argparse.Namespace, env: Mapping[str, str]) -> DaemonConfig:
    """:func:`load_config` for a namespace parsed with :func:`add_arguments`."""
    path = getattr(args, "config", None) or env.get(CONFIG_ENV) or None
    return load_config(path, env, vars(args))
