"""``motiond serve`` as a process: SIGHUP reloads under traffic, SIGTERM drains, systemd hears it.

Each test runs ``python -m motiond.cli serve`` in a subprocess with JSON logs on
its stderr and a datagram socket as ``$NOTIFY_SOCKET``; endpoints are
``tcp://127.0.0.1:*`` (the ``ready`` log line says what was bound).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import zmq
from daemon_helpers import WAIT, Daemon, NotifyListener, Subscriber, sample, scrape, subprocess_env

from motiond.daemon.replay import replay

pytestmark = pytest.mark.data


@contextmanager
def traffic(paths: list[Path], to: str, ctx: zmq.Context[Any]) -> Iterator[threading.Thread]:
    """Two streams replayed in real time, looping, until the block ends."""
    stop = threading.Event()
    errors: list[BaseException] = []

    def run() -> None:
        try:
            replay(paths, to, streams=2, rate="realtime", frames_per_message=4, loop=True,
                   context=ctx, stop=stop, send_timeout=1.0)  # fmt: skip
        except BaseException as err:  # reported below
            errors.append(err)

    thread = threading.Thread(target=run, name="test-traffic", daemon=True)
    thread.start()
    try:
        yield thread
    finally:
        stop.set()
        thread.join(WAIT)
    assert not errors, errors


def test_sighup_reloads_under_traffic_and_systemd_hears_it(
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    cmu_dir: Path,
    tmp_path: Path,
    context: zmq.Context[Any],
) -> None:
    from motiond.trainer.labelled import find_labelled
    from motiond.trainer.train import TrainConfig, train_bundle

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    listener = NotifyListener(str(tmp_path / "notify.sock"))
    daemon = Daemon(bundle, subprocess_env(str(tmp_path / "notify.sock")))
    try:
        assert listener.wait("READY=1")
        ready = daemon.ready
        first_sha = ready["model"]["sha256"]
        sub = Subscriber.connect(context, ready["publish"])
        paths = [p for p, label in tiny_held_out if label in ("walk", "golf")]
        with traffic(paths, ready["ingest"][0], context):
            sub.collect(lambda: len(sub.motion) >= 4, what="predictions before the reload")

            # Retrain into the same path (another GPDM budget: another sha256), then SIGHUP.
            items = find_labelled(cmu_dir, cmu_dir / "INDEX.tsv", classes=("walk", "golf", "sit"))
            held = {str(p) for p, _ in tiny_held_out}
            retrained = tmp_path / "retrained"
            train_items = [it for it in items if str(it.path) not in held]
            train_bundle(retrained, train_items, TrainConfig(gpdm_rounds=3, max_frames=150))
            bundle.rename(tmp_path / "old")
            retrained.rename(bundle)
            daemon.signal(signal.SIGHUP)
            reloading = listener.wait("RELOADING=1")
            assert any(line.startswith("MONOTONIC_USEC=") for line in reloading.split("\n"))
            listener.wait("READY=1")
            swapped = daemon.wait_log("model_swapped")
            second_sha = swapped["model"]["sha256"]
            assert second_sha != first_sha
            # Both streams go on under the new model (their declarations carried over).
            sub.collect(
                lambda: (
                    {p["stream"] for p in sub.motion if p["model"]["sha256"] == second_sha}
                    == {"replay-0", "replay-1"}
                ),
                what="predictions of the new model for both streams",
            )
            states = [(s["state"], s.get("reload")) for s in sub.statuses]
            assert ("reloading", None) in states
            assert ("ready", "ok") in states

            # A corrupt bundle: the reload fails, the old model keeps serving.
            target = bundle / "prototypes.npz"
            data = bytearray(target.read_bytes())
            data[len(data) // 2] ^= 0xFF
            target.write_bytes(bytes(data))
            daemon.signal(signal.SIGHUP)
            listener.wait("RELOADING=1")
            listener.wait("READY=1")
            failure = daemon.wait_log("reload_failed")
            assert "prototypes.npz" in failure["message"] or "sha256" in failure["message"]
            sub.collect(
                lambda: (
                    ("ready", "failed") in [(s["state"], s.get("reload")) for s in sub.statuses]
                ),
                what="the failed reload's status",
            )
            n = len(sub.motion)
            sub.collect(lambda: len(sub.motion) >= n + 4, what="predictions after the failure")
            assert {p["model"]["sha256"] for p in sub.motion[n:]} == {second_sha}

            # Damaged past the hash check: the manifest vouches for an archive that is none.
            target.write_bytes(b"PK\x03\x04 not an archive")
            manifest = json.loads((bundle / "manifest.json").read_text())
            manifest["files"]["prototypes.npz"]["sha256"] = hashlib.sha256(
                target.read_bytes()
            ).hexdigest()
            (bundle / "manifest.json").write_text(json.dumps(manifest))
            daemon.signal(signal.SIGHUP)
            failure = daemon.wait_log("reload_failed")
            assert "BundleError" in failure["message"]
            assert "prototypes.npz" in failure["message"]
            n = len(sub.motion)
            sub.collect(lambda: len(sub.motion) >= n + 4, what="predictions after the second")
            assert {p["model"]["sha256"] for p in sub.motion[n:]} == {second_sha}
            got = scrape(ready["http_port"])
            assert sample(got, "motiond_reloads_total", result="ok") == 1
            assert sample(got, "motiond_reloads_total", result="failed") == 2
            assert sample(got, "motiond_model_info", **swapped["model"]) == 1
            assert sample(got, "motiond_internal_errors_total", stage="batch") == 0
            assert sub.errors == []  # no stream was refused after the swap

            daemon.signal(signal.SIGTERM)
            assert daemon.proc.wait(WAIT) == 0
        listener.wait("STOPPING=1")
        sub.collect(
            lambda: any(s["state"] == "stopping" for s in sub.statuses),
            timeout=2,
            what="status/ stopping",
        )
    finally:
        daemon.close()
        listener.close()


def test_sigterm_drains_and_exits_0_in_bounded_time(
    tiny_bundle: Path,
    tiny_held_out: list[tuple[Path, str]],
    context: zmq.Context[Any],
) -> None:
    address = f"@motiond-test-{uuid.uuid4().hex}"  # the abstract namespace
    listener = NotifyListener(address)
    daemon = Daemon(tiny_bundle, subprocess_env(address))
    try:
        listener.wait("READY=1")
        sub = Subscriber.connect(context, daemon.ready["publish"])
        paths = [p for p, label in tiny_held_out if label in ("walk", "golf")]
        with traffic(paths, daemon.ready["ingest"][0], context):
            sub.collect(lambda: len(sub.motion) >= 2, what="predictions")
            started = time.monotonic()
            daemon.signal(signal.SIGTERM)
            code = daemon.proc.wait(WAIT)
            elapsed = time.monotonic() - started
        assert code == 0
        # drain_seconds (1) + linger (0.2) + closing, with room for a loaded machine.
        assert elapsed < 4.0, elapsed
        listener.wait("STOPPING=1")
        sub.collect(
            lambda: any(s["state"] == "stopping" for s in sub.statuses),
            timeout=2,
            what="status/ stopping",
        )
        assert any(r.get("event") == "stopped" for r in daemon.log)
    finally:
        daemon.close()
        listener.close()


def test_a_broken_bundle_stops_the_start_with_status_2(tmp_path: Path) -> None:
    env = subprocess_env("")
    args = [sys.executable, "-m", "motiond.cli", "serve", "--model", str(tmp_path / "none"),
            "--http-bind", "127.0.0.1:0", "--ingest-bind", "tcp://127.0.0.1:*",
            "--publish-bind", "tcp://127.0.0.1:*"]  # fmt: skip
    done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "motiond serve: error:" in done.stderr
    assert "manifest.json" in done.stderr
