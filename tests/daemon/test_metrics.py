"""The daemon's Prometheus metrics: names, types, labels and pre-initialised series."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.parser import text_string_to_metric_families

from motiond.daemon.metrics import HANDSHAKE_KINDS, DaemonMetrics
from motiond.daemon.protocol import PUBLISH_KINDS, REJECT_REASONS, RESTART_REASONS

TYPES = {
    "motiond_messages_received": "counter",
    "motiond_frames_received": "counter",
    "motiond_messages_rejected": "counter",
    "motiond_frames_rejected": "counter",
    "motiond_windows_classified": "counter",
    "motiond_predictions": "counter",
    "motiond_active_streams": "gauge",
    "motiond_stream_evictions": "counter",
    "motiond_streams_refused": "counter",
    "motiond_stream_gaps": "counter",
    "motiond_stream_restarts": "counter",
    "motiond_internal_errors": "counter",
    "motiond_end_to_end_latency_seconds": "histogram",
    "motiond_inference_seconds": "histogram",
    "motiond_batch_frames": "histogram",
    "motiond_model": "info",
    "motiond_reloads": "counter",
    "motiond_curve_handshake_failures": "counter",
    "motiond_ingest_disconnects": "counter",
    "motiond_ingest_connections": "gauge",
    "motiond_published": "counter",
    "motiond_kafka_assigned_partitions": "gauge",
    "motiond_kafka_rebalance_partitions": "counter",
    "motiond_kafka_lag_messages": "gauge",
    "motiond_kafka_client_errors": "counter",
}


@pytest.fixture
def metrics() -> DaemonMetrics:
    return DaemonMetrics(CollectorRegistry())


def scrape(metrics: DaemonMetrics) -> str:
    return generate_latest(metrics.registry).decode()


def samples(metrics: DaemonMetrics) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    out = {}
    for family in text_string_to_metric_families(scrape(metrics)):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_names_and_types(metrics: DaemonMetrics) -> None:
    text = scrape(metrics)
    declared = {
        tuple(line.split()[2:4])
        for line in text.splitlines()
        if line.startswith("# TYPE") and not line.split()[2].endswith("_created")
    }
    # The 0.0.4 text format names counters ..._total and shows Info as a gauge ..._info.
    suffix = {"counter": "_total", "info": "_info"}
    expected = {
        (name + suffix.get(kind, ""), "gauge" if kind == "info" else kind)
        for name, kind in TYPES.items()
    }
    assert declared == expected


def test_fixed_label_values_exist_at_zero(metrics: DaemonMetrics) -> None:
    got = samples(metrics)
    for reason in REJECT_REASONS:
        assert got[("motiond_messages_rejected_total", (("reason", reason),))] == 0
        assert got[("motiond_frames_rejected_total", (("reason", reason),))] == 0
    for kind in PUBLISH_KINDS:
        assert got[("motiond_published_total", (("kind", kind),))] == 0
    for kind in HANDSHAKE_KINDS:
        assert got[("motiond_curve_handshake_failures_total", (("kind", kind),))] == 0
    assert got[("motiond_reloads_total", (("result", "ok"),))] == 0
    assert got[("motiond_reloads_total", (("result", "failed"),))] == 0
    for reason in ("ttl", "rebalance"):
        assert got[("motiond_stream_evictions_total", (("reason", reason),))] == 0
    for event in ("assigned", "revoked", "lost"):
        assert got[("motiond_kafka_rebalance_partitions_total", (("event", event),))] == 0
    assert RESTART_REASONS == ("epoch", "declared_seq0")
    for reason in RESTART_REASONS:
        assert got[("motiond_stream_restarts_total", (("reason", reason),))] == 0


def test_batch_updates(metrics: DaemonMetrics) -> None:
    metrics.received(messages=10, frames=40)
    metrics.rejected("non_finite", frames=4)
    metrics.rejected("undecodable")
    metrics.classified(7)
    metrics.set_model("cmu9", "3", "ab" * 32, labels=["walk", "run", "unknown"])
    metrics.predicted("walk", 5)
    metrics.set_active_streams(3)
    metrics.evicted("ttl", 2)
    metrics.refused_stream()
    metrics.restarted("epoch", 2)
    metrics.observe_latency([0.001, 0.002, 2.0])
    metrics.observe_inference(0.0005, frames=300)
    metrics.reloaded(ok=True)
    metrics.reloaded(ok=False)
    metrics.handshake_failed("auth")
    metrics.published_messages("motion", 5)
    got = samples(metrics)
    assert got[("motiond_messages_received_total", ())] == 10
    assert got[("motiond_frames_received_total", ())] == 40
    assert got[("motiond_messages_rejected_total", (("reason", "non_finite"),))] == 1
    assert got[("motiond_frames_rejected_total", (("reason", "non_finite"),))] == 4
    assert got[("motiond_messages_rejected_total", (("reason", "undecodable"),))] == 1
    assert got[("motiond_windows_classified_total", ())] == 7
    assert got[("motiond_predictions_total", (("label", "walk"),))] == 5
    assert got[("motiond_predictions_total", (("label", "unknown"),))] == 0
    assert got[("motiond_active_streams", ())] == 3
    assert got[("motiond_stream_evictions_total", (("reason", "ttl"),))] == 2
    assert got[("motiond_streams_refused_total", ())] == 1
    assert got[("motiond_stream_restarts_total", (("reason", "epoch"),))] == 2
    assert got[("motiond_stream_restarts_total", (("reason", "declared_seq0"),))] == 0
    assert got[("motiond_end_to_end_latency_seconds_count", ())] == 3
    assert got[("motiond_end_to_end_latency_seconds_bucket", (("le", "0.001"),))] == 1
    assert got[("motiond_end_to_end_latency_seconds_bucket", (("le", "5e-05"),))] == 0
    assert got[("motiond_end_to_end_latency_seconds_bucket", (("le", "1.0"),))] == 2
    assert got[("motiond_inference_seconds_count", ())] == 1
    assert got[("motiond_batch_frames_bucket", (("le", "512.0"),))] == 1
    assert got[("motiond_batch_frames_bucket", (("le", "256.0"),))] == 0
    assert got[("motiond_reloads_total", (("result", "failed"),))] == 1
    assert got[("motiond_curve_handshake_failures_total", (("kind", "auth"),))] == 1
    assert got[("motiond_published_total", (("kind", "motion"),))] == 5
    model = ("motiond_model_info", (("name", "cmu9"), ("sha256", "ab" * 32), ("version", "3")))
    assert got[model] == 1


def test_one_model_info_series_after_reload(metrics: DaemonMetrics) -> None:
    metrics.set_model("cmu9", "3", "aa")
    metrics.set_model("cmu9", "4", "bb")
    infos = [k for k in samples(metrics) if k[0] == "motiond_model_info"]
    assert infos == [("motiond_model_info", (("name", "cmu9"), ("sha256", "bb"), ("version", "4")))]


def test_unknown_fixed_labels_are_refused(metrics: DaemonMetrics) -> None:
    with pytest.raises(ValueError, match="rejection reason"):
        metrics.rejected("typo")
    with pytest.raises(ValueError, match="publish kind"):
        metrics.published_messages("prediction")
    with pytest.raises(ValueError, match="eviction reason"):
        metrics.evicted("full")
    with pytest.raises(ValueError, match="restart reason"):
        metrics.restarted("gap")


def test_registries_are_independent() -> None:
    a, b = DaemonMetrics(CollectorRegistry()), DaemonMetrics(CollectorRegistry())
    a.refused_stream()
    assert samples(b)[("motiond_streams_refused_total", ())] == 0


def test_docs_table_lists_every_metric(metrics: DaemonMetrics) -> None:
    """docs/metrics.md has one row per metric, under its exposed name and type."""
    text = (Path(__file__).parents[2] / "docs" / "metrics.md").read_text()
    rows = dict(re.findall(r"^\| `(motiond_\w+)` \| ([a-z ()]+?) \|", text, flags=re.M))
    suffix = {"counter": "_total", "info": "_info"}
    expected = {
        name + suffix.get(kind, ""): "gauge (info)" if kind == "info" else kind
        for name, kind in TYPES.items()
    }
    assert rows == expected
