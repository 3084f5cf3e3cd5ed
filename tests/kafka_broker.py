"""A real single-node Apache Kafka broker (KRaft) for tests, from Maven Central jars.

Imported by name (``tests/`` is on the path). :func:`kafka_libs` resolves the
broker's jars once with ``mvn dependency:copy-dependencies`` (``tests/kafka/pom.xml``)
into ``build/kafka/libs``, with Maven's own repository in ``build/kafka/m2``:
everything stays in the workspace and out of git. :class:`Broker` formats a
fresh data folder, starts ``kafka.Kafka`` with the machine's Java on free
loopback ports, waits for the port, and stops it (SIGTERM, then SIGKILL) even
when the test fails.

Where Java, Maven or the jars are missing, or the broker does not start,
:func:`unavailable` fails the test under ``CI=true`` and skips it elsewhere,
with the reason.
"""

from __future__ import annotations

import base64
import os
import shutil
import signal
import socket
import subprocess
import time
import uuid
from pathlib import Path
from typing import NoReturn

import pytest

ROOT = Path(__file__).resolve().parents[1]
FILES = ROOT / "tests" / "kafka"
CACHE = ROOT / "build" / "kafka"
#: Bounds (s): a cold resolve takes about 20 s, a broker start 4-9 s on 2 cores.
RESOLVE_TIMEOUT = 600.0
START_TIMEOUT = 90.0
STOP_TIMEOUT = 15.0


def unavailable(reason: str) -> NoReturn:
    """Fail under CI (the broker must run there), skip elsewhere."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"Kafka broker unavailable in CI: {reason}", pytrace=False)
    pytest.skip(f"Kafka broker unavailable: {reason}")


def kafka_libs() -> Path:
    """The broker's jars (resolved on first use); calls :func:`unavailable` when it cannot."""
    libs = CACHE / "libs"
    done = CACHE / "libs.done"
    pom = FILES / "pom.xml"
    if done.is_file() and done.read_text() == pom.read_text():
        return libs
    java, mvn = shutil.which("java"), shutil.which("mvn")
    if java is None or mvn is None:
        unavailable(
            f"{'java' if java is None else 'mvn'} is not on PATH "
            "(Debian: apt-get install default-jre-headless maven)"
        )
    shutil.rmtree(libs, ignore_errors=True)
    CACHE.mkdir(parents=True, exist_ok=True)
    cmd = [
        mvn, "-q", "-B", "-f", str(pom), f"-Dmaven.repo.local={CACHE / 'm2'}",
        "dependency:copy-dependencies", f"-DoutputDirectory={libs}",
    ]  # fmt: skip
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=RESOLVE_TIMEOUT)
    except subprocess.TimeoutExpired:
        unavailable(f"mvn did not resolve the Kafka jars within {RESOLVE_TIMEOUT:g} s")
    if out.returncode != 0 or not list(libs.glob("kafka_2.13-*.jar")):
        unavailable(f"mvn could not resolve the Kafka jars: {(out.stdout + out.stderr)[-800:]}")
    done.write_text(pom.read_text())
    return libs


def cluster_id() -> str:
    """A random Kafka cluster id, as ``StorageTool random-uuid`` makes (without a JVM start)."""
    while True:
        text = base64.urlsafe_b64encode(uuid.uuid4().bytes).decode().rstrip("=")
        if not text.startswith("-"):  # Kafka avoids ids that read as command-line options
            return text


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _accepts(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


class Broker:
    """One KRaft broker+controller on 127.0.0.1 with its data in ``workdir``.

    Use as a context manager; :attr:`bootstrap` is ``127.0.0.1:PORT``.
    """

    def __init__(self, workdir: Path, libs: Path) -> None:
        self.workdir = workdir
        self.libs = libs
        self.port = free_port()
        self.controller_port = free_port()
        self.bootstrap = f"127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.start_seconds = 0.0

    def _java(self, *args: str) -> list[str]:
        java = shutil.which("java")
        assert java is not None
        return [
            java, "-Xms256m", "-Xmx512m",
            f"-Dlog4j2.configurationFile={FILES / 'log4j2.properties'}",
            f"-Dkafka.logs.dir={self.workdir / 'logs'}",
            "-cp", f"{self.libs}/*", *args,
        ]  # fmt: skip

    def __enter__(self) -> Broker:
        data = self.workdir / "data"
        shutil.rmtree(data, ignore_errors=True)  # a formatted folder refuses a new cluster id
        (self.workdir / "logs").mkdir(parents=True, exist_ok=True)
        config = self.workdir / "server.properties"
        config.write_text(
            (FILES / "server.properties")
            .read_text()
            .replace("@BROKER_PORT@", str(self.port))
            .replace("@CONTROLLER_PORT@", str(self.controller_port))
            .replace("@DATA_DIR@", str(data))
        )
        t0 = time.monotonic()
        try:
            subprocess.run(
                self._java("kafka.tools.StorageTool", "format", "--config", str(config),
                           "--cluster-id", cluster_id(), "--standalone"),
                capture_output=True, text=True, timeout=60, check=True,
            )  # fmt: skip
        except subprocess.SubprocessError as err:
            unavailable(f"cannot format the broker's storage: {err}")
        out = open(self.workdir / "logs" / "stdout.log", "wb")
        self.proc = subprocess.Popen(
            self._java("kafka.Kafka", str(config)),
            stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True,
        )  # fmt: skip
        out.close()
        deadline = time.monotonic() + START_TIMEOUT
        while not _accepts(self.port):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                log = self.log_tail()
                self.stop()
                unavailable(f"the broker did not open port {self.port}: {log}")
            time.sleep(0.2)
        self.start_seconds = time.monotonic() - t0
        return self

    def log_tail(self, chars: int = 1500) -> str:
        texts = []
        for name in ("stdout.log", "server.log"):
            path = self.workdir / "logs" / name
            if path.is_file():
                texts.append(f"{name}: {path.read_text(errors='replace')[-chars:]}")
        return "\n".join(texts)

    def stop(self) -> None:
        proc, self.proc = self.proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(STOP_TIMEOUT)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(STOP_TIMEOUT)

    def __exit__(self, *exc: object) -> None:
        self.stop()
