"""Daemon settings: precedence, parsing from each source, errors, and their documentation."""

from __future__ import annotations

import argparse
import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from motiond.daemon.config import (
    CONFIG_ENV,
    SETTINGS,
    DaemonConfig,
    add_arguments,
    config_from_args,
    env_var,
    flag,
    format_default,
    load_config,
    parse_host_port,
)
from motiond.errors import ConfigError

DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
BASE = {"model": "bundles/cmu9"}


def toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "motiond.toml"
    path.write_text(text)
    return path


def test_defaults() -> None:
    config = load_config(None, {}, BASE)
    for setting in SETTINGS:
        if setting.name != "model":
            expected = setting.default
            got = getattr(config, setting.name)
            assert (list(got) if isinstance(got, tuple) else got) == expected, setting.name
    assert config.model == "bundles/cmu9"
    assert config.ingest_connect == ()
    assert not config.curve


def test_config_has_one_attribute_per_setting() -> None:
    assert [f.name for f in fields(DaemonConfig)] == [s.name for s in SETTINGS]
    assert len({s.name for s in SETTINGS}) == len(SETTINGS)
    assert env_var(SETTINGS[0]) == "MOTIOND_MODEL"
    assert flag(next(s for s in SETTINGS if s.name == "stream_ttl_seconds")) == (
        "--stream-ttl-seconds"
    )


def test_status_interval_defaults_to_five_seconds_and_zero_turns_it_off() -> None:
    assert load_config(None, {}, BASE).status_interval_seconds == 5.0
    env = {"MOTIOND_STATUS_INTERVAL_SECONDS": "0"}
    assert load_config(None, env, BASE).status_interval_seconds == 0.0
    with pytest.raises(ConfigError, match=r"status_interval_seconds \(flag"):
        load_config(None, env, {**BASE, "status_interval_seconds": "-0.1"})


def test_precedence(tmp_path: Path) -> None:
    path = toml(tmp_path, 'model = "from-file"\ntop_k = 4\nsmoothing_windows = 2\nsndhwm = 7\n')
    env = {"MOTIOND_TOP_K": "5", "MOTIOND_SMOOTHING_WINDOWS": "3", "MOTIOND_MODEL": "from-env"}
    cli = {"top_k": "6", "model": None, "command": "serve", "run": print}  # non-settings ignored
    config = load_config(path, env, cli)
    assert (config.top_k, config.smoothing_windows, config.sndhwm) == (6, 3, 7)
    assert config.model == "from-env"
    assert load_config(path, env, {}).top_k == 5
    assert load_config(path, {}, {}).top_k == 4
    assert load_config(None, {}, {"model": "m"}).top_k == 3


# name, environment text, TOML text, flag value (as argparse gives it), expected
CASES: list[tuple[str, str, str, Any, Any]] = [
    ("model", "/srv/m", '"/srv/m"', "/srv/m", "/srv/m"),
    ("top_k", " 5 ", "5", "5", 5),
    ("drain_seconds", "2.5", "2.5", "2.5", 2.5),
    ("drain_seconds", "2", "2", "2", 2.0),
    ("status_interval_seconds", "0.2", "0.2", "0.2", 0.2),
    ("status_interval_seconds", "0", "0", "0", 0.0),
    ("window_seconds", "1.5", "1.5", "1.5", 1.5),
    ("rejection", "no", "false", False, False),
    ("rejection", "ON", "true", True, True),
    ("rejection", "0", "false", False, False),
    ("publish_mode", "change", '"change"', "change", "change"),
    ("http_bind", "", '""', "", ""),
    (
        "ingest_connect",
        "tcp://a:1, tcp://b:2",
        '["tcp://a:1", "tcp://b:2"]',
        ["tcp://a:1,tcp://b:2"],
        ("tcp://a:1", "tcp://b:2"),
    ),
    ("ingest_connect", "", "[]", [], ()),
    ("http_bind", "[::1]:9108", '"[::1]:9108"', "[::1]:9108", "[::1]:9108"),
    ("log_level", "debug", '"debug"', "debug", "debug"),
]


@pytest.mark.parametrize(("name", "env_text", "toml_text", "flag_value", "expected"), CASES)
def test_every_type_parses_from_every_source(
    tmp_path: Path, name: str, env_text: str, toml_text: str, flag_value: Any, expected: Any
) -> None:
    base = {} if name == "model" else BASE
    path = toml(tmp_path, f"{name} = {toml_text}\n")
    assert getattr(load_config(path, {}, base), name) == expected
    env = {f"MOTIOND_{name.upper()}": env_text}
    assert getattr(load_config(None, env, base), name) == expected
    assert getattr(load_config(None, {}, {**base, name: flag_value}), name) == expected


def test_empty_environment_value_unsets_a_nullable_setting(tmp_path: Path) -> None:
    path = toml(tmp_path, "window_seconds = 2.0\nhop_seconds = 0.5\n")
    config = load_config(path, {"MOTIOND_WINDOW_SECONDS": ""}, BASE)
    assert config.window_seconds is None
    assert config.hop_seconds == 0.5


def test_argparse_flags(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    path = toml(tmp_path, 'model = "m"\nrejection = true\n')
    args = parser.parse_args(
        [
            "--config",
            str(path),
            "--top-k",
            "7",
            "--no-rejection",
            "--ingest-connect",
            "tcp://a:1,tcp://b:2",
            "--ingest-connect",
            "tcp://c:3",
            "--publish-mode",
            "change",
        ]
    )
    config = config_from_args(args, {"MOTIOND_TOP_K": "5"})
    assert config.top_k == 7
    assert config.rejection is False
    assert config.ingest_connect == ("tcp://a:1", "tcp://b:2", "tcp://c:3")
    assert config.publish_mode == "change"
    # Without --config the file comes from $MOTIOND_CONFIG.
    bare = parser.parse_args([])
    assert config_from_args(bare, {CONFIG_ENV: str(path)}).model == "m"
    with pytest.raises(ConfigError, match="model is required"):
        config_from_args(bare, {})


ERRORS: list[tuple[str, str, str]] = [
    # source ("file", "env", "flag"), name = value in that source's syntax, expected message part
    ("file", 'top_k = "3"', r"top_k \(file .*\): expected an integer >= 1, got '3'"),
    ("env", "top_k=three", r"top_k \(environment variable MOTIOND_TOP_K\): expected an integer"),
    ("flag", "top_k=0", r"top_k \(flag --top-k\): expected an integer >= 1, got 0"),
    ("file", "top_k = true", r"expected an integer"),
    ("file", "top_k = 2.5", r"expected an integer"),
    ("env", "drain_seconds=-1", r"drain_seconds .* >= 0"),
    ("env", "drain_seconds=nan", r"drain_seconds"),
    ("env", "status_interval_seconds=-1", r"status_interval_seconds .* >= 0, got -1\.0"),
    (
        "file",
        "status_interval_seconds = -0.5",
        r"status_interval_seconds .*: expected a number >= 0",
    ),
    ("flag", "status_interval_seconds=inf", r"status_interval_seconds"),
    ("file", 'status_interval_seconds = "5"', r"status_interval_seconds .*: expected a number"),
    ("file", "window_seconds = 0", r"window_seconds .* > 0"),
    ("env", "rejection=maybe", r"rejection .*: expected true/false"),
    ("file", 'rejection = "yes"', r"rejection .*: expected true or false"),
    ("flag", "publish_mode=sometimes", r"publish_mode .*: expected one of 'every', 'change'"),
    ("file", "log_format = 3", r"log_format"),
    ("file", 'ingest_connect = "tcp://a:1"', r"ingest_connect .*: expected a list of strings"),
    ("file", "ingest_connect = [1]", r"ingest_connect"),
    ("env", "ingest_connect=tcp://a", r"ingest_connect .*: expected a tcp:// endpoint with a port"),
    ("env", "ingest_bind=localhost:5555", r"ingest_bind .*: expected a ZeroMQ endpoint"),
    ("env", "publish_bind=", r"publish_bind"),
    ("flag", "http_bind=9108", r"http_bind .*: expected HOST:PORT"),
    ("flag", "http_bind=host:70000", r"http_bind"),
]


@pytest.mark.parametrize(("source", "assignment", "message"), ERRORS)
def test_errors_name_setting_source_expectation(
    tmp_path: Path, source: str, assignment: str, message: str
) -> None:
    name, _, value = (part.strip() for part in assignment.partition("="))
    path, env, cli = None, {}, dict(BASE)
    if source == "file":
        path = toml(tmp_path, assignment + "\n")
    elif source == "env":
        env = {f"MOTIOND_{name.upper()}": value}
    else:
        cli[name] = value  # argparse gives strings
    with pytest.raises(ConfigError, match=message):
        load_config(path, env, cli)


def test_unknown_file_keys_suggest_the_setting(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown setting 'topk'; did you mean 'top_k'\?"):
        load_config(toml(tmp_path, "topk = 3\n"), {}, BASE)
    with pytest.raises(ConfigError, match="top-level keys"):
        load_config(toml(tmp_path, "[serve]\ntop_k = 3\n"), {}, BASE)
    with pytest.raises(ConfigError, match=r"unknown setting 'zzz'$"):
        load_config(toml(tmp_path, "zzz = 3\n"), {}, BASE)


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml", {}, BASE)
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(toml(tmp_path, "top_k = = 3\n"), {}, BASE)


def test_python_values_as_flags_are_type_checked() -> None:
    assert load_config(None, {}, {**BASE, "top_k": 9, "rejection": False}).top_k == 9
    with pytest.raises(ConfigError, match=r"http_bind \(flag --http-bind\): expected a string"):
        load_config(None, {}, {**BASE, "http_bind": 9108})


def test_unrelated_environment_is_ignored() -> None:
    env = {"MOTIOND_DATA": "/data", "MOTIOND_CONFIG_X": "1", "TOP_K": "x"}
    assert load_config(None, env, BASE).top_k == 3


def test_rules_across_settings(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="model is required"):
        load_config(None, {}, {})
    with pytest.raises(ConfigError, match="no ingest"):
        load_config(None, {"MOTIOND_INGEST_BIND": ""}, BASE)
    only_sub = load_config(
        None, {"MOTIOND_INGEST_BIND": "", "MOTIOND_INGEST_CONNECT": "tcp://cam:7000"}, BASE
    )
    assert only_sub.ingest_connect == ("tcp://cam:7000",)
    with pytest.raises(ConfigError, match=r"hop_seconds 2.0 .* longer than window_seconds 1.0"):
        load_config(None, {"MOTIOND_WINDOW_SECONDS": "1", "MOTIOND_HOP_SECONDS": "2"}, BASE)
    with pytest.raises(ConfigError, match=r"shard_index 2 \(environment .*below shard_count 2"):
        load_config(None, {"MOTIOND_SHARD_INDEX": "2"}, {**BASE, "shard_count": 2})
    second = load_config(None, {"MOTIOND_SHARD_INDEX": "1"}, {**BASE, "shard_count": 2})
    assert (second.shard_index, second.shard_count) == (1, 2)
    with pytest.raises(ConfigError, match=r"shard_count 2 .* with ingest_connect"):
        load_config(None, {"MOTIOND_INGEST_CONNECT": "tcp://cam:7000"}, {**BASE, "shard_count": 2})
    with pytest.raises(ConfigError, match=r"curve_allow_dir is\s+empty"):
        load_config(None, {}, {**BASE, "curve_secret_key": "server.key_secret"})
    with pytest.raises(ConfigError, match=r"curve_secret_key is\s+empty"):
        load_config(None, {}, {**BASE, "curve_allow_dir": "clients"})
    curve = load_config(
        None, {}, {**BASE, "curve_secret_key": "server.key_secret", "curve_allow_dir": "clients"}
    )
    assert curve.curve


def test_parse_host_port() -> None:
    assert parse_host_port("127.0.0.1:9108") == ("127.0.0.1", 9108)
    assert parse_host_port("[::1]:0") == ("::1", 0)
    assert parse_host_port(":80") == ("", 80)
    for bad in ("9108", "host:", "host:x", "host:65536"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_host_port(bad)


ROW = re.compile(
    r"^\| `([a-z_]+)` \| ([^|]+) \| `([^`]*)` \| `([A-Z_]+)` \| `([-a-z]+)` \| (.+) \|$"
)


def test_docs_document_every_setting_and_nothing_else() -> None:
    rows = {m[1]: m for line in DOCS.read_text().splitlines() if (m := ROW.match(line))}
    assert set(rows) == {s.name for s in SETTINGS}, "docs/configuration.md table != SETTINGS"
    for setting in SETTINGS:
        row = rows[setting.name]
        assert row[3] == format_default(setting), f"{setting.name}: default in docs"
        assert row[4] == env_var(setting), f"{setting.name}: environment variable in docs"
        assert row[5] == flag(setting), f"{setting.name}: flag in docs"


def test_the_deployment_example_is_a_valid_configuration() -> None:
    deploy = Path(__file__).resolve().parents[2] / "deploy"
    config = load_config(deploy / "motiond.toml", {}, {})
    assert config.curve
    unit = (deploy / "motiond.service").read_text()
    for line in ("Type=notify", "ExecReload=/bin/kill -HUP $MAINPID", "WatchdogSec="):
        assert line in unit
