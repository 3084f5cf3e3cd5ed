"""Coverage-guided fuzzing (atheris / libFuzzer) of what parses untrusted bytes (not a test).

Targets:

- ``ingest``: the daemon's ingest path without sockets. Each input is split
  into up to 16 messages that go through a started :class:`Server`'s intake
  and batch processing (``Intake.add`` then ``Server._process``: decode,
  finiteness, pipeline, publish on an inproc PUB socket). A finding is any
  message that ``motiond_internal_errors_total`` counts (an exception the
  server had to survive), or a message not accounted for (received ==
  rejected + taken).
- ``manifest``, ``preprocess``, ``prototypes``, ``projection``: the bundle
  loader. The input replaces one file of a real bundle (the manifest's sha256
  entries made right, so the bytes reach the parsers), then
  ``build_pipeline`` runs (load, settings, smoke test). A finding is any
  exception that is not a :class:`~motiond.errors.MotiondError`.

Each target starts from the real file (or valid messages) as its seed and runs
for ``--seconds``; findings are collected, not fatal, and the summary prints
the executions, the executions per second and each distinct finding (its type
and where it was raised) with a reproducing input saved under ``--out``.
``tests/daemon/test_fuzz.py`` runs the same targets with hypothesis, briefly.

atheris is the ``fuzz`` extra (``.venv/bin/pip install -e '.[fuzz]'``). Usage::

    MOTIOND_DATA=../shared/data .venv/bin/python bench/fuzz.py ingest --seconds 300
    .venv/bin/python bench/fuzz.py all --seconds 120 --model DIR

Without ``--model`` a quick three-class bundle is trained first (a few seconds).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import logging
import sys
import tempfile
import time
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import atheris
import msgpack
import numpy as np

with atheris.instrument_imports(include=["motiond"]):
    from motiond.daemon.build import build_pipeline
    from motiond.daemon.config import load_config
    from motiond.daemon.intake import Batch
    from motiond.daemon.protocol import REJECT_REASONS, encode_ingest
    from motiond.daemon.server import Server
    from motiond.errors import MotiondError
    from motiond.models.bundle import MANIFEST, read_bundle, sha256_bytes

REPO = Path(__file__).resolve().parents[1]
TARGETS = ("ingest", "manifest", "preprocess", "prototypes", "projection")
FILES = {
    "manifest": MANIFEST,
    "preprocess": "preprocess.json",
    "prototypes": "prototypes.npz",
    "projection": "projection.onnx",
}


class Findings:
    """Distinct findings by (type, file:line of the innermost motiond frame)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.seen: dict[tuple[str, str], int] = {}
        self.runs = 0

    def add(self, exc: BaseException, data: bytes) -> None:
        where = "?"
        for frame in traceback.extract_tb(exc.__traceback__):
            path = Path(frame.filename).resolve()
            if path.is_relative_to(REPO) and path != Path(__file__).resolve():
                where = f"{path.relative_to(REPO)}:{frame.lineno}"
        key = (type(exc).__name__, where)
        if key not in self.seen:
            self.seen[key] = 0
            path = self.out / f"finding-{len(self.seen)}-{type(exc).__name__}.bin"
            path.write_bytes(data)
            print(f"NEW FINDING {key}: {exc!r} -> {path}", file=sys.stderr, flush=True)
            traceback.print_exception(exc, file=sys.stderr)
        self.seen[key] += 1


def ingest_target(bundle: Path, findings: Findings) -> tuple[Callable[[bytes], None], list[bytes]]:
    name = uuid.uuid4().hex
    config = load_config(
        None,
        {},
        {
            "model": str(bundle),
            "ingest_bind": f"inproc://fuzz-in-{name}",
            "publish_bind": f"inproc://fuzz-out-{name}",
            "http_bind": "",
            "linger_ms": 0,
            "max_frames_per_message": 64,
            "max_message_bytes": 65536,
            "max_streams": 64,
            "status_interval_seconds": 0,
            "log_format": "text",
        },
    )
    server = Server(config)
    server.start()
    logging.getLogger("motiond").setLevel(logging.CRITICAL)  # rejections are the point
    metric = server.registry.get_sample_value
    model = server.model
    channels = list(model.channels)

    def counts() -> tuple[float, float, float]:
        internal = sum(
            metric("motiond_internal_errors_total", {"stage": s}) or 0 for s in ("message", "batch")
        )
        rejected = sum(
            metric("motiond_messages_rejected_total", {"reason": r}) or 0 for r in REJECT_REASONS
        )
        return internal, rejected, metric("motiond_messages_received_total") or 0

    def one(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        raws = []
        for _ in range(fdp.ConsumeIntInRange(1, 16)):
            if fdp.ConsumeBool():
                raws.append(fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 512)))
                continue
            d = fdp.PickValueInList([len(channels), 3, 62])
            k = fdp.ConsumeIntInRange(1, 8)
            msg: dict[str, Any] = {
                "v": 1,
                "stream": fdp.PickValueInList(["a", "b", "c", fdp.ConsumeUnicodeNoSurrogates(4)]),
                "seq": fdp.ConsumeIntInRange(0, 8),
                "t": fdp.ConsumeRegularFloat(),
                "frames": np.asarray(
                    fdp.ConsumeFloatListInRange(k * d, -1e6, 1e6), dtype="<f4"
                ).tobytes(),
            }
            if fdp.ConsumeBool():
                msg["channels"] = fdp.PickValueInList(
                    [channels, channels[::-1], channels[:-1], [*channels, "x"], ["p", "q", "r"]]
                )
            if fdp.ConsumeBool():
                msg["rate"] = fdp.ConsumeFloatInRange(1.0, 2000.0)
            if fdp.ConsumeBool():
                msg["epoch"] = fdp.ConsumeIntInRange(0, 3)
            raws.append(msgpack.packb(msg, use_bin_type=True))
        internal, rejected, received = counts()
        batch = Batch()
        for raw in raws:
            batch = server.intake.add(batch, raw, time.perf_counter(), server._process)
        server._process(batch)
        internal2, rejected2, received2 = counts()
        if internal2 != internal:
            findings.add(RuntimeError("motiond_internal_errors_total rose"), data)
        if received2 - received != len(raws) or rejected2 - rejected > len(raws):
            findings.add(RuntimeError("messages not accounted for"), data)
        server.intake.evict(time.monotonic() + 1e6)  # forget the streams: state stays small

    seeds = [
        encode_ingest("a", 0, 0.0, np.zeros((4, len(channels)), np.float32), channels, 120.0),
        encode_ingest("a", 1, 0.1, np.ones((4, len(channels)), np.float32)),
    ]
    return one, seeds


def bundle_target(
    bundle: Path, which: str, findings: Findings
) -> tuple[Callable[[bytes], None], list[bytes]]:
    original = read_bundle(bundle)
    files = {n: original.read_bytes(n) for n in original.files}
    manifest = dict(original.manifest)
    name = FILES[which]
    seed = (bundle / MANIFEST).read_bytes() if which == "manifest" else files[name]
    scratch = Path(tempfile.mkdtemp(prefix="motiond-fuzz-"))
    for n, data in files.items():
        (scratch / n).write_bytes(data)
    config = load_config(None, {}, {"model": str(scratch), "log_format": "text"})

    def one(data: bytes) -> None:
        if which == "manifest":
            text = data
        else:
            (scratch / name).write_bytes(data)
            entry = {"sha256": sha256_bytes(data), "bytes": len(data)}
            text = json.dumps({**manifest, "files": {**manifest["files"], name: entry}}).encode()
        (scratch / MANIFEST).write_bytes(text)
        try:
            build_pipeline(config)
        except MotiondError:
            pass
        except Exception as exc:
            findings.add(exc, data)

    return one, [seed]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("target", choices=[*TARGETS, "all"])
    parser.add_argument("--seconds", type=float, default=60.0, help="per target")
    parser.add_argument("--model", help="bundle directory (default: train a quick one)")
    parser.add_argument("--out", default="build/fuzz", help="where findings are saved")
    args, libfuzzer = parser.parse_known_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.model:
        bundle = Path(args.model)
    else:
        from bench_daemon import train_quick

        bundle = train_quick(Path(tempfile.mkdtemp()) / "fuzz-bundle")
    if args.target == "all":
        # libFuzzer runs once per process: one child per target.
        import subprocess

        for target in TARGETS:
            cmd = [sys.executable, __file__, target, "--seconds", str(args.seconds)]
            subprocess.run([*cmd, "--model", str(bundle), "--out", str(out / target)], check=False)
        return 0

    findings = Findings(out)
    if args.target == "ingest":
        one, seeds = ingest_target(bundle, findings)
    else:
        one, seeds = bundle_target(bundle, args.target, findings)
    corpus = Path(tempfile.mkdtemp(prefix=f"motiond-corpus-{args.target}-"))
    for i, seed in enumerate(seeds):
        (corpus / f"seed-{i}").write_bytes(seed)
    deadline = time.monotonic() + args.seconds
    started = time.monotonic()

    def test_one_input(data: bytes) -> None:
        findings.runs += 1
        one(data)
        if time.monotonic() >= deadline:
            took = time.monotonic() - started
            print(
                f"fuzz {args.target}: {findings.runs} executions in {took:.0f} s "
                f"({findings.runs / took:.0f}/s), {len(findings.seen)} distinct findings"
                + "".join(f"\n  {k[0]} at {k[1]}: {n} inputs" for k, n in findings.seen.items()),
                flush=True,
            )
            os._exit(1 if findings.seen else 0)

    max_len = max(len(s) for s in seeds) * 2 + 4096
    atheris.Setup(
        [sys.argv[0], f"-max_len={max_len}", "-rss_limit_mb=4096", *libfuzzer, str(corpus)],
        test_one_input,
    )
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    sys.exit(main())
