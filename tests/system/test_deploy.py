"""deploy/ as shipped: the systemd unit, the container image, Kubernetes, Prometheus, Grafana.

Each file is checked by the tool that would refuse it (``systemd-analyze
verify``, ``promtool``, the Kubernetes JSON schemas of ``kubernetes-validate``,
a container engine where one works), and against the daemon: the settings it
names load, its ports and paths are the daemon's, and every metric the rules
and the dashboard query is exported by a running ``motiond serve``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml
from daemon_helpers import WAIT, http_get
from prometheus_client.parser import text_string_to_metric_families

from motiond.daemon.config import DaemonConfig, load_config, parse_host_port

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
PROMETHEUS = DEPLOY / "prometheus"
DASHBOARD = DEPLOY / "grafana" / "motiond.json"
#: The oldest Kubernetes the manifests are for: the pod-index label of StatefulSet pods.
KUBERNETES_VERSION = "1.28.0"
IN_CI = os.environ.get("CI", "").lower() == "true"


def run(*args: str | Path, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout, check=False
    )


def config_of(text: str, tmp_path: Path, env: dict[str, str] | None = None) -> DaemonConfig:
    """The daemon's settings from a TOML text, as ``motiond serve --config`` reads it."""
    path = tmp_path / f"{uuid.uuid4().hex}.toml"
    path.write_text(text)
    return load_config(path, env or {}, {})


# --------------------------------------------------------------------- systemd


def test_systemd_accepts_the_unit(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed (no systemd here)")
    unit = (DEPLOY / "motiond.service").read_text()
    installed = "/opt/motiond/venv/bin/motiond"
    assert f"ExecStart={installed} serve" in unit
    # verify checks that ExecStart= exists: this venv's motiond stands in for it.
    here = Path(sys.executable).parent / "motiond"
    assert here.is_file(), f"{here} is missing: is the package installed in this venv?"

    def verify(text: str) -> list[str]:
        path = tmp_path / "motiond.service"
        path.write_text(text.replace(installed, str(here)))
        result = run(analyze, "verify", path)
        # Lines about other units (a host's own broken units) are not ours.
        ours = [line for line in result.stderr.splitlines() if "motiond.service" in line]
        return ours if result.returncode == 0 else [*ours, f"exit status {result.returncode}"]

    assert verify(unit) == []
    # The check bites: a misspelt key is reported.
    assert any("WatchdogSecs" in line for line in verify(unit + "WatchdogSecs=30s\n"))


# ------------------------------------------------------------------- container


def instructions(path: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Containerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", path.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), " ".join(rest.split())))
    return out


def test_the_containerfile_has_what_production_needs(tmp_path: Path) -> None:
    steps = instructions(DEPLOY / "Containerfile")
    froms = [i for i, (word, _) in enumerate(steps) if word == "FROM"]
    assert len(froms) >= 2, "multi-stage: a build stage and a run stage"
    first_stage = steps[froms[0]][1].split()
    assert first_stage[-2].upper() == "AS"
    build = first_stage[-1]
    final = steps[froms[-1] :]
    words = [word for word, _ in final]
    assert f"--from={build}" in " ".join(args for word, args in final if word == "COPY")
    # The run stage brings no compiler and no source tree: only the environment.
    assert not any(
        word == "COPY" and "--from" not in args and " src" in args for word, args in final
    )

    users = [args for word, args in final if word == "USER"]
    assert users, "the run stage sets USER"
    assert users[-1].split(":")[0] not in {"root", "0"}
    assert ("STOPSIGNAL", "SIGTERM") in final
    assert "ENTRYPOINT" in words

    # The settings the image starts with.
    configs = [args.split() for word, args in final if word == "COPY" and "container.toml" in args]
    assert configs, "the image ships deploy/container.toml"
    target = configs[0][-1]
    env = " ".join(args for word, args in final if word == "ENV")
    assert f"MOTIOND_CONFIG={target}" in env
    config = config_of((DEPLOY / "container.toml").read_text(), tmp_path)
    # MOTIOND_* settings in ENV would override a file mounted over the image's.
    assert re.findall(r"MOTIOND_(\w+)=", env) == ["CONFIG"]

    # The bundle is a volume, the model setting points into it.
    volumes = [json.loads(args) for word, args in final if word == "VOLUME"]
    assert [config.model] in volumes
    # The ports are the daemon's.
    http_host, http_port = parse_host_port(config.http_bind)
    assert http_host == "0.0.0.0"
    exposed = {int(p) for word, args in final if word == "EXPOSE" for p in args.split()}
    ports = {int(e.rsplit(":", 1)[1]) for e in (config.ingest_bind, config.publish_bind)}
    assert exposed == {*ports, http_port}

    # HEALTHCHECK asks the readiness endpoint on that port.
    checks = [args for word, args in final if word == "HEALTHCHECK"]
    assert len(checks) == 1
    assert f"http://127.0.0.1:{http_port}/readyz" in checks[0]
    assert "CMD" in checks[0].split()

    # Every path copied from the build context exists.
    for word, args in steps:
        if word == "COPY" and "--from" not in args:
            for source in args.split()[:-1]:
                assert (ROOT / source).exists(), f"COPY {source}: no such file"


def container_engine() -> str | None:
    for engine in ("podman", "docker"):
        path = shutil.which(engine)
        if path is not None and run(path, "info", timeout=30).returncode == 0:
            return path
    return None


def test_the_container_image_builds() -> None:
    engine = container_engine()
    if engine is None:
        pytest.skip("no working container engine (podman or docker with a running daemon)")
    tag = f"motiond-test:{uuid.uuid4().hex[:12]}"
    result = run(engine, "build", "-f", DEPLOY / "Containerfile", "-t", tag, ROOT, timeout=1200)
    assert result.returncode == 0, result.stderr[-3000:]
    try:
        inspect = run(engine, "image", "inspect", tag)
        assert inspect.returncode == 0, inspect.stderr
        image = json.loads(inspect.stdout)[0]
        config = image.get("Config") or image.get("config") or {}
        assert config.get("User") not in (None, "", "root", "0")
        assert config.get("StopSignal") == "SIGTERM"
        assert "/readyz" in " ".join((config.get("Healthcheck") or {}).get("Test", []))
        version = run(engine, "run", "--rm", "--entrypoint", "motiond", tag, "--help")
        assert version.returncode == 0, version.stderr
    finally:
        run(engine, "image", "rm", "-f", tag)


# ------------------------------------------------------------------ kubernetes


def manifests(folder: Path) -> dict[str, list[dict[str, Any]]]:
    """Every resource of the folder's YAML files by file name (kustomization.yaml aside)."""
    return {
        path.name: [doc for doc in yaml.safe_load_all(path.read_text()) if doc]
        for path in sorted(folder.glob("*.yaml"))
        if path.name != "kustomization.yaml"
    }


def resource(folder: Path, kind: str) -> dict[str, Any]:
    found = [r for docs in manifests(folder).values() for r in docs if r["kind"] == kind]
    assert len(found) == 1, f"{folder.name}: expected one {kind}, found {len(found)}"
    return found[0]


@pytest.mark.parametrize("folder", [K8S, K8S / "kafka"], ids=["shards", "kafka"])
def test_kubernetes_manifests_match_the_schemas(folder: Path) -> None:
    files = manifests(folder)
    for name, docs in files.items():
        assert docs, f"{name} holds no resource"
        for doc in docs:
            # strict: a misspelt or misplaced field is an error, not ignored.
            kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)
    kustomization = yaml.safe_load((folder / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == sorted(files)
    kinds = {r["kind"] for docs in files.values() for r in docs}
    assert {"ConfigMap", "Service", "PodDisruptionBudget"} <= kinds
    assert kinds & {"StatefulSet", "Deployment"}


def test_the_schema_check_bites() -> None:
    pdb = resource(K8S, "PodDisruptionBudget")
    spec = dict(pdb["spec"])
    spec["maxUnavailabel"] = spec.pop("maxUnavailable")
    with pytest.raises(kubernetes_validate.ValidationError, match="maxUnavailabel"):
        kubernetes_validate.validate({**pdb, "spec": spec}, KUBERNETES_VERSION, strict=True)


def per_stream_memory() -> tuple[float, float]:
    """(idle MiB, KiB per stream) as docs/performance.md states them."""
    text = " ".join((ROOT / "docs" / "performance.md").read_text().split())
    per_stream = re.search(r"Memory is about \d+-(\d+) KiB per stream", text)
    idle = re.search(r"An idle daemon holds about (\d+) MiB", text)
    assert per_stream, "docs/performance.md no longer states the memory per stream"
    assert idle, "docs/performance.md no longer states the memory of an idle daemon"
    return float(idle[1]), float(per_stream[1])


def mebibytes(quantity: str) -> float:
    units = {"Ki": 1 / 1024, "Mi": 1.0, "Gi": 1024.0}
    number, unit = re.fullmatch(r"(\d+)([KMG]i)", quantity).groups()  # type: ignore[union-attr]
    return int(number) * units[unit]


def check_pod(pod: dict[str, Any], config: DaemonConfig, streams: int) -> None:
    """A pod template against the daemon's settings: ports, probes, resources, shutdown."""
    (container,) = pod["spec"]["containers"]
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    http_port = parse_host_port(config.http_bind)[1]
    assert ports["http"] == http_port
    assert ports["publish"] == int(config.publish_bind.rsplit(":", 1)[1])
    if "ingest" in ports:
        assert ports["ingest"] == int(config.ingest_bind.rsplit(":", 1)[1])
    notes = pod["metadata"]["annotations"]
    assert notes["prometheus.io/scrape"] == "true"
    assert notes["prometheus.io/port"] == str(http_port)
    assert notes["prometheus.io/path"] == "/metrics"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    for probe in ("livenessProbe", "readinessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["port"] == "http"
    # Stopping drains and lingers before the kill.
    grace = pod["spec"]["terminationGracePeriodSeconds"]
    assert grace > config.drain_seconds + config.linger_ms / 1000
    # Memory from the benchmark's figures, for max_streams streams.
    idle, per_stream = per_stream_memory()
    needed = idle + streams * per_stream / 1024
    requests, limits = container["resources"]["requests"], container["resources"]["limits"]
    assert mebibytes(requests["memory"]) >= needed
    assert mebibytes(limits["memory"]) >= mebibytes(requests["memory"])
    assert float(requests["cpu"]) >= 1  # one core per daemon
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    assert pod["spec"]["securityContext"]["runAsNonRoot"] is True
    mounts = {m["name"]: m for m in container["volumeMounts"]}
    assert mounts["bundles"]["readOnly"] is True
    assert config.model.startswith(mounts["bundles"]["mountPath"] + "/")
    assert Path(mounts["config"]["mountPath"]) / "motiond.toml" == Path(
        container["args"][container["args"].index("--config") + 1]
    )


def test_the_shards_are_consistent_with_the_daemon(tmp_path: Path) -> None:
    sts = resource(K8S, "StatefulSet")
    toml = resource(K8S, "ConfigMap")["data"]["motiond.toml"]
    replicas = sts["spec"]["replicas"]
    for index in range(replicas):
        config = config_of(toml, tmp_path, {"MOTIOND_SHARD_INDEX": str(index)})
        assert (config.shard_index, config.shard_count) == (index, replicas)
    (container,) = sts["spec"]["template"]["spec"]["containers"]
    env = {e["name"]: e for e in container["env"]}
    shard = env["MOTIOND_SHARD_INDEX"]["valueFrom"]["fieldRef"]["fieldPath"]
    assert shard == "metadata.labels['apps.kubernetes.io/pod-index']"
    check_pod(sts["spec"]["template"], config, config.max_streams)
    service = resource(K8S, "Service")
    assert service["spec"]["clusterIP"] == "None"  # a name per shard
    assert sts["spec"]["serviceName"] == service["metadata"]["name"]
    labels = sts["spec"]["template"]["metadata"]["labels"]
    for selector in (
        service["spec"]["selector"],
        resource(K8S, "PodDisruptionBudget")["spec"]["selector"]["matchLabels"],
        sts["spec"]["selector"]["matchLabels"],
    ):
        assert selector.items() <= labels.items()


def test_the_kafka_variant_is_consistent_with_the_daemon(tmp_path: Path) -> None:
    deployment = resource(K8S / "kafka", "Deployment")
    config = config_of(resource(K8S / "kafka", "ConfigMap")["data"]["motiond.toml"], tmp_path)
    assert config.shard_count == 1  # Kafka partitions the streams
    check_pod(deployment["spec"]["template"], config, config.max_streams)
    args = deployment["spec"]["template"]["spec"]["containers"][0]["args"]
    ingest = args[args.index("--ingest") + 1]
    assert re.fullmatch(r"kafka://[\w.-]+:\d+/[\w.-]+\?group=[\w.-]+", ingest)
    shard_labels = resource(K8S, "StatefulSet")["spec"]["selector"]["matchLabels"]
    assert not shard_labels.items() <= deployment["spec"]["template"]["metadata"]["labels"].items()


# ------------------------------------------------------------------ prometheus


def promtool() -> str:
    path = shutil.which("promtool")
    if path is None:
        if IN_CI:
            pytest.fail("promtool is missing: .ci/run installs Debian's prometheus package")
        pytest.skip("promtool is not installed (apt-get install prometheus)")
    return path


@pytest.mark.parametrize(
    "command",
    [
        ("check", "rules", "motiond-rules.yml"),
        ("test", "rules", "motiond-rules.test.yml"),
        ("check", "config", "prometheus.yml"),
    ],
    ids=" ".join,
)
def test_promtool(command: tuple[str, ...]) -> None:
    tool = promtool()
    result = subprocess.run(
        [tool, *command], cwd=PROMETHEUS, capture_output=True, text=True, timeout=60, check=False
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "SUCCESS" in result.stdout + result.stderr


def test_alerts_cover_what_operators_watch() -> None:
    rules = yaml.safe_load((PROMETHEUS / "motiond-rules.yml").read_text())
    alerts = {r["alert"]: r for g in rules["groups"] for r in g["rules"] if "alert" in r}
    expected = {
        "MotiondDown": "up{",
        "MotiondNoFrames": "motiond_frames_received_total",
        "MotiondRejectingMessages": "motiond_messages_rejected:ratio",
        "MotiondLatencyHigh": "motiond_end_to_end_latency_seconds:p99",
        "MotiondReloadFailed": 'motiond_reloads_total{result="failed"}',
        "MotiondIngestGaps": "motiond_stream_gaps_total",
    }
    for name, needle in expected.items():
        assert needle in alerts[name]["expr"], name
    # Every alert is unit-tested in motiond-rules.test.yml.
    tests = yaml.safe_load((PROMETHEUS / "motiond-rules.test.yml").read_text())
    tested = {
        case["alertname"]
        for test in tests["tests"]
        for case in test.get("alert_rule_test", [])
        if case.get("exp_alerts")
    }
    assert set(expected) <= tested


# --------------------------------------------------------------------- grafana


def dashboard_queries(dashboard: dict[str, Any]) -> list[str]:
    queries = [t["expr"] for p in dashboard["panels"] for t in p.get("targets", [])]
    for var in dashboard["templating"]["list"]:
        query = var.get("query")
        if isinstance(query, dict):
            queries.append(query["query"])
    return queries


def test_the_dashboard_shows_what_operators_watch() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    panels = dashboard["panels"]
    assert len({p["id"] for p in panels}) == len(panels)
    for p in panels:
        assert p["targets"], p["title"]
        assert p["datasource"]["uid"] == "${datasource}"
        assert all(t["expr"].strip() and t["refId"] for t in p["targets"])
    by_expr = {t["expr"]: p["title"] for p in panels for t in p["targets"]}
    wanted = [
        r"motiond_active_streams",
        r"rate\(motiond_frames_received_total",
        r"histogram_quantile\(0\.99, .*motiond_end_to_end_latency_seconds_bucket",
        r"histogram_quantile\(0\.5, .*motiond_end_to_end_latency_seconds_bucket",
        r"sum by \(reason\) \(rate\(motiond_messages_rejected_total",
        r"sum by \(label\) \(rate\(motiond_predictions_total",
        r"motiond_reloads_total",
    ]
    for pattern in wanted:
        assert any(re.search(pattern, e) for e in by_expr), f"no panel queries {pattern}"
    variables = {v["name"] for v in dashboard["templating"]["list"]}
    assert {"datasource", "job", "instance"} <= variables


# -------------------------------------------------------------------- contract

NAME = re.compile(r"[a-zA-Z_:][a-zA-Z0-9_:]*")
MATCHER = re.compile(r"(motiond_\w+)\{([^}]*)\}")
LABEL = re.compile(r'(\w+)\s*=~?\s*"([^"$]*)"')


def queried() -> tuple[set[str], set[tuple[str, str, str]]]:
    """Metric names and (metric, label, value) matchers in the rules and the dashboard."""
    rules = yaml.safe_load((PROMETHEUS / "motiond-rules.yml").read_text())
    queries = [r["expr"] for g in rules["groups"] for r in g["rules"]]
    queries += dashboard_queries(json.loads(DASHBOARD.read_text()))
    names: set[str] = set()
    matchers: set[tuple[str, str, str]] = set()
    for query in queries:
        # Recording rules (level:metric:operation) hold colons; metrics never do.
        names |= {n for n in NAME.findall(query) if n.startswith("motiond_") and ":" not in n}
        for metric, inside in MATCHER.findall(query):
            matchers |= {
                (metric, label, value)
                for label, value in LABEL.findall(inside)
                if label not in {"job", "instance"} and value
            }
    return names, matchers


@pytest.fixture
def running_daemon(tiny_bundle: Path) -> Iterator[int]:
    """A real ``motiond serve`` on 127.0.0.1; yields its HTTP port."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOTIOND_")}
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    args = [sys.executable, "-m", "motiond.cli", "serve", "--model", str(tiny_bundle),
            "--ingest-bind", "tcp://127.0.0.1:*", "--publish-bind", "tcp://127.0.0.1:*",
            "--http-bind", "127.0.0.1:0", "--log-format", "json", "--drain-seconds", "0",
            "--linger-ms", "0"]  # fmt: skip
    proc = subprocess.Popen(
        args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 30
        port = None
        for line in proc.stderr:
            if time.monotonic() > deadline:
                break
            record = json.loads(line) if line.startswith("{") else {}
            if record.get("event") == "ready":
                port = record["http_port"]
                break
        assert port is not None, f"motiond serve did not get ready (exit {proc.poll()})"
        yield port
    finally:
        proc.terminate()
        try:
            proc.wait(WAIT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(WAIT)


@pytest.mark.data
def test_every_metric_queried_is_exported(running_daemon: int) -> None:
    status, text = http_get(running_daemon, "/metrics")
    assert status == 200
    samples = [s for family in text_string_to_metric_families(text) for s in family.samples]
    exported = {s.name for s in samples}
    values = {(s.name, k, v) for s in samples for k, v in s.labels.items()}
    names, matchers = queried()
    assert len(names) >= 15, names  # the extraction found the queries
    assert names - exported == set(), "queried but not exported"
    assert matchers - values == set(), "label values queried but not exported"
