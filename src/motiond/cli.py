"""The ``motiond`` command line: one command, one subcommand per job."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from motiond import __version__
from motiond.errors import MotiondError

if TYPE_CHECKING:
    from motiond.daemon.security import CurveClient


def _cmd_describe(args: argparse.Namespace) -> int:
    from motiond.trainer.describe import (
        LatentSettings,
        describe,
        dump_json,
        format_description,
        read_labels,
    )

    labels = read_labels(args.labels) if args.labels else None
    latent = LatentSettings(
        method=args.latent,
        dynamics_order=args.dynamics_order,
        n_rounds=args.rounds,
        balanced=args.balanced,
    )
    desc = describe(
        args.files,
        labels=labels,
        target_rate=args.rate,
        rule=args.rule,
        latent=latent,
        skeleton=args.skeleton,
        frame_rate=args.frame_rate,
        n_jobs=args.jobs,
        scheduler=args.scheduler,
    )
    print(dump_json(desc) if args.json else format_description(desc))
    if args.plot:
        from motiond.trainer.plots import plot_description

        for path in plot_description(desc, args.plot):
            print(f"wrote {path}", file=sys.stderr)
    return 0


def _curve_client(args: argparse.Namespace) -> CurveClient | None:
    from motiond.daemon.security import load_curve_client

    return load_curve_client(args.curve_server_key, args.curve_client_key)


def _add_rule_arguments(p: argparse.ArgumentParser, default: str) -> None:
    """``--rule``, ``--hysteresis-margin``/``-windows``, ``--switch-cost`` of train, evaluate."""
    p.add_argument(
        "--rule",
        choices=("majority", "hysteresis", "forward"),
        help=f"the published-label rule ({default})",
    )
    p.add_argument(
        "--hysteresis-margin",
        type=float,
        metavar="M",
        help=f"hysteresis: the lead (log-score) a new label needs ({default})",
    )
    p.add_argument(
        "--hysteresis-windows",
        type=int,
        metavar="K",
        help=f"hysteresis: in how many windows in a row a new label must lead ({default})",
    )
    p.add_argument(
        "--switch-cost",
        type=float,
        metavar="C",
        help=f"forward: the log-score a change of label costs ({default})",
    )
    p.add_argument(
        "--onset-margin",
        type=float,
        metavar="M",
        help=f"the lead (log-score) of the window that opens a stream's first label; "
        f"0: the first window's label ({default})",
    )


def _train_config(args: argparse.Namespace) -> Any:
    from motiond.trainer.train import TrainConfig

    overrides = {
        "mode": args.mode,
        "gpdm_rounds": args.rounds,
        "max_frames": args.max_frames,
        "n_jobs": args.jobs,
        "window_seconds": args.window,
        "hop_seconds": args.hop,
        "rejection_k": args.rejection_k,
        "smoothing_windows": args.smoothing,
        "label_rule": args.rule,
        "hysteresis_margin": args.hysteresis_margin,
        "hysteresis_windows": args.hysteresis_windows,
        "switch_cost": args.switch_cost,
        "onset_margin": args.onset_margin,
        "projection_centres": args.centres,
        "root_joint": args.root_joint,
        "name": args.name,
    }
    if args.config:
        return TrainConfig.from_toml(args.config, **overrides)
    return TrainConfig(**{k: v for k, v in overrides.items() if v is not None})


def _add_data_arguments(p: argparse.ArgumentParser) -> None:
    """``--data``/``--labels`` of train and evaluate: one or several data folders."""
    p.add_argument(
        "--data",
        action="append",
        metavar="DIR",
        help="folder of the motion files (repeatable, one per --labels); with --labels and "
        "no --data, each table's paths are relative to its own folder",
    )
    p.add_argument(
        "--labels",
        action="append",
        metavar="TSV",
        help="labels table (columns file, label; subject, fps optional; paths relative to "
        "its DIR; repeatable); default: one subfolder of each DIR per class",
    )


def _split_classes(text: str | None) -> list[str] | None:
    return [c.strip() for c in text.split(",") if c.strip()] if text else None


def _cmd_train(args: argparse.Namespace) -> int:
    from motiond.trainer.labelled import find_labelled
    from motiond.trainer.train import format_manifest, train_bundle

    cfg = _train_config(args)
    items = find_labelled(
        args.data, args.labels, classes=_split_classes(args.classes), exclude=args.exclude_class
    )
    trained = train_bundle(args.out, items, cfg, overwrite=args.overwrite)
    from motiond.models.bundle import read_bundle

    print(format_manifest(read_bundle(args.out).manifest))
    print(f"wrote {args.out} in {trained.seconds:.1f} s", file=sys.stderr)
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    import json

    from motiond.models.recogniser import load_recogniser
    from motiond.trainer.train import format_manifest

    model = load_recogniser(args.bundle)
    if args.json:
        print(json.dumps(model.manifest, indent=1))
    else:
        print(format_manifest(model.manifest))
    if args.plot:
        from motiond.trainer.plots import plot_bundle

        for path in plot_bundle(model, args.bundle, args.plot):
            print(f"wrote {path}", file=sys.stderr)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from motiond.daemon.pipeline import PipelineSettings
    from motiond.models.recogniser import load_recogniser
    from motiond.trainer.evaluate import evaluate
    from motiond.trainer.labelled import find_labelled

    model = load_recogniser(args.model)
    items = find_labelled(args.data, args.labels, classes=_split_classes(args.classes))
    settings = PipelineSettings(
        max_streams=len(items) + 1,
        rejection=not args.no_rejection,
        smoothing=args.smoothing,
        rule=args.rule,
        hysteresis_margin=args.hysteresis_margin,
        hysteresis_windows=args.hysteresis_windows,
        switch_cost=args.switch_cost,
        onset_margin=args.onset_margin,
    )
    if args.continuous:
        from motiond.trainer.continuous import evaluate_continuous

        cont = evaluate_continuous(model, items, settings=settings)
        print(cont.dump_json() if args.json else cont.format())
        if args.plot:
            from motiond.trainer.plots import plot_timelines

            print(f"wrote {plot_timelines(cont, args.plot)}", file=sys.stderr)
        return 0
    ev = evaluate(model, items, settings=settings)
    print(ev.dump_json() if args.json else ev.format())
    if args.plot:
        from motiond.trainer.plots import plot_confusion

        print(f"wrote {plot_confusion(ev.report, args.plot)}", file=sys.stderr)
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    from motiond.daemon.replay import format_stats, replay

    stats = replay(
        args.files,
        args.to,
        streams=args.streams,
        rate=args.rate,
        frames_per_message=args.frames_per_message,
        stream_prefix=args.stream_prefix,
        loop=args.loop,
        duration=args.duration,
        curve=_curve_client(args),
    )
    print(format_stats(stats))
    return 0


def _cmd_watch(args: argparse.Namespace) -> int:
    from motiond.daemon.watch import watch

    stats = watch(
        args.address,
        stream=args.stream,
        errors=args.errors,
        json_lines=args.json,
        count=args.count,
        timeout=args.timeout,
        curve=_curve_client(args),
    )
    print(stats.summary(), file=sys.stderr)
    # Scripts ask "did N predictions come within S seconds?": no is status 1.
    return 1 if stats.timed_out else 0


def _cmd_proxy(args: argparse.Namespace) -> int:
    from motiond.daemon.proxy import main as proxy

    return proxy(args.upstreams, args.bind, sndhwm=args.sndhwm)


def _cmd_serve(args: argparse.Namespace) -> int:
    from motiond.daemon.config import config_from_args
    from motiond.daemon.server import main as serve

    return serve(config_from_args(args, os.environ))


def _add_curve_client_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--curve-server-key", metavar="PUBFILE", help="the daemon's public key file (CURVE)"
    )
    p.add_argument(
        "--curve-client-key", metavar="CERTFILE", help="this client's .key_secret file (CURVE)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand (the CLI reference is docs/cli.md)."""
    from motiond.models.invariants import RULES

    parser = argparse.ArgumentParser(
        prog="motiond",
        description="Recognise human motion from skeleton frames with GPDM latent curves "
        "and 3-D curve moment invariants.",
    )
    parser.add_argument("--version", action="version", version=f"motiond {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser(
        "describe",
        help="latent curves, moment invariants and distances of motion files",
        description="For each motion file: its latent curve, the four curve moment invariants "
        "(m0..m3) and the normalised distance matrix, as in the paper's Tables II and III.",
    )
    p.add_argument(
        "files", nargs="+", metavar="FILE", help="motion files (.amc .bvh .csv .npy .npz)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument("--plot", metavar="DIR", help="write latent_curves.png and distances.png here")
    p.add_argument(
        "--labels", metavar="TSV", help="labels table (columns file, label) to mark classes"
    )
    p.add_argument(
        "--latent",
        choices=("gpdm", "pca"),
        default="gpdm",
        help="latent curve: a per-file GPDM (the paper) or its PCA initialisation (gpdm)",
    )
    p.add_argument(
        "--dynamics-order", type=int, choices=(1, 2), default=1, help="GPDM dynamics order (1)"
    )
    p.add_argument("--rounds", type=int, default=100, help="GPDM optimisation rounds (100)")
    p.add_argument("--balanced", action="store_true", help="balanced GPDM (dynamics x D/Q)")
    p.add_argument("--jobs", type=int, default=1, help="parallel fits (processes; -1: all cores)")
    p.add_argument(
        "--scheduler", metavar="ADDRESS", help="run the fits on a Dask scheduler (tcp://host:port)"
    )
    p.add_argument("--rate", type=float, default=40.0, help="preprocessed frame rate in Hz (40)")
    p.add_argument("--rule", choices=RULES, default="exact", help="discrete moment rule (exact)")
    p.add_argument("--skeleton", metavar="ASF", help="ASF skeleton for AMC files (default: beside)")
    p.add_argument(
        "--frame-rate", type=float, metavar="HZ", help="frame rate of CSV/NPY files without one"
    )
    p.set_defaults(run=_cmd_describe)

    p = sub.add_parser(
        "train",
        help="fit a recognition bundle on labelled motion files",
        description="Fit the preprocessing, the GPDM latent spaces, the ONNX projection and the "
        "invariant prototypes on labelled motion files, and write a model bundle.",
    )
    _add_data_arguments(p)
    p.add_argument("--classes", metavar="A,B,...", help="train only these classes")
    p.add_argument(
        "--exclude-class",
        action="append",
        default=[],
        metavar="X",
        help="leave class X out (repeatable; to measure rejection)",
    )
    p.add_argument("--out", required=True, metavar="BUNDLE_DIR", help="bundle directory to write")
    p.add_argument("--config", metavar="TOML", help="training settings file (docs/training.md)")
    p.add_argument(
        "--mode",
        choices=("motiond", "paper"),
        help="per-class latent spaces (motiond, default) or one shared space (paper)",
    )
    p.add_argument("--rounds", type=int, help="GPDM optimisation rounds (100)")
    p.add_argument("--max-frames", type=int, help="GPDM frames per class (400)")
    p.add_argument("--jobs", type=int, help="parallel GPDM fits (1; -1: every core)")
    p.add_argument("--window", type=float, metavar="S", help="window length in seconds (1.0)")
    p.add_argument("--hop", type=float, metavar="S", help="hop between windows in seconds (0.25)")
    p.add_argument(
        "--rejection-k", type=float, metavar="K", help="thresholds at mean + K std (5.0)"
    )
    p.add_argument(
        "--smoothing",
        type=int,
        metavar="K",
        help="windows of the majority rule (5)",
    )
    _add_rule_arguments(p, "recorded in the manifest")
    p.add_argument(
        "--centres",
        type=int,
        metavar="M",
        help="most back-constraint centres per class in the projection (200; 0: all)",
    )
    p.add_argument(
        "--root-joint",
        metavar="JOINT",
        help="the joint that carries the body's translation (root; e.g. Hips in BVH)",
    )
    p.add_argument("--name", help="model name in the manifest (default: the folder's name)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bundle")
    p.set_defaults(run=_cmd_train)

    p = sub.add_parser(
        "inspect",
        help="show a bundle's manifest",
        description="Verify a bundle (format, version, sha256 of every file) and print its "
        "manifest: classes, thresholds, window, training summary.",
    )
    p.add_argument("bundle", metavar="BUNDLE", help="bundle directory")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON")
    p.add_argument(
        "--plot", metavar="DIR", help="write each class's latent curves and prototype clouds here"
    )
    p.set_defaults(run=_cmd_inspect)

    p = sub.add_parser(
        "evaluate",
        help="score a bundle on labelled files through the streaming pipeline",
        description="Stream labelled files frame by frame through the daemon's pipeline and "
        "report window accuracy, macro-F1, per-class recall, the confusion matrix, file "
        "accuracy, rejection and per-window cost.",
    )
    p.add_argument("--model", required=True, metavar="BUNDLE", help="bundle directory")
    _add_data_arguments(p)
    p.add_argument("--classes", metavar="A,B,...", help="evaluate only files of these classes")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--plot", metavar="DIR", help="write confusion.png (--continuous: timelines.png) here"
    )
    p.add_argument(
        "--continuous",
        action="store_true",
        help="stream each file whole and score the published label over time against its "
        "spans (frame accuracy, segmental F1, edit score, change latency, flicker)",
    )
    p.add_argument("--no-rejection", action="store_true", help="never predict unknown")
    p.add_argument(
        "--smoothing",
        type=int,
        metavar="K",
        help="windows of the majority rule (default: the bundle's; 1: none)",
    )
    _add_rule_arguments(p, "default: the bundle's")
    p.set_defaults(run=_cmd_evaluate)

    p = sub.add_parser(
        "replay",
        help="send motion files to a daemon as live skeleton streams",
        description="Replay motion files over ZeroMQ PUSH as N streams (stream i plays file "
        "i % len(FILE)), in real time or as fast as the daemon takes them.",
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="motion files (.amc .bvh .csv .npz)")
    p.add_argument(
        "--to",
        required=True,
        action="append",
        metavar="ADDR",
        help="the daemon's ingest endpoint (tcp://host:5555); repeat for daemons sharing the "
        "streams, in shard order; or a Kafka topic, kafka://HOST:PORT/TOPIC (keyed by stream id)",
    )
    p.add_argument("--streams", type=int, default=1, metavar="N", help="number of streams (1)")
    p.add_argument(
        "--rate", choices=("realtime", "max"), default="realtime", help="pacing (realtime)"
    )
    p.add_argument(
        "--frames-per-message", type=int, default=1, metavar="K", help="frames per message (1)"
    )
    p.add_argument(
        "--stream-prefix",
        default="replay-",
        metavar="P",
        help="stream ids are P0, P1, ... (replay-)",
    )
    p.add_argument("--loop", action="store_true", help="start each file over at its end")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    _add_curve_client_options(p)
    p.set_defaults(run=_cmd_replay)

    p = sub.add_parser(
        "watch",
        help="print a daemon's predictions",
        description="Subscribe to a daemon's publish endpoint and print one line per prediction; "
        "sequence gaps (predictions PUB dropped) are reported on stderr.",
    )
    p.add_argument(
        "--from",
        dest="address",
        required=True,
        action="append",
        metavar="ADDR",
        help="the daemon's publish endpoint (tcp://host:5556); repeat for several daemons",
    )
    p.add_argument("--stream", metavar="ID", help="only this stream")
    p.add_argument("--errors", action="store_true", help="also print rejected inputs")
    p.add_argument("--json", action="store_true", help="one JSON object per message")
    p.add_argument("--count", type=int, metavar="N", help="stop after N predictions")
    p.add_argument(
        "--timeout", type=float, metavar="S", help="stop after S seconds (status 1 if short)"
    )
    _add_curve_client_options(p)
    p.set_defaults(run=_cmd_watch)

    p = sub.add_parser(
        "proxy",
        help="one publish endpoint for the predictions of several daemons",
        description="Connect an XSUB socket to each daemon's publish endpoint and bind one XPUB "
        "endpoint for subscribers (zmq.proxy): subscriptions go up, predictions come down. "
        "SIGTERM stops it.",
    )
    p.add_argument(
        "--from",
        dest="upstreams",
        required=True,
        action="append",
        metavar="ADDR",
        help="a daemon's publish endpoint (tcp://host:5556); repeat for each replica",
    )
    p.add_argument(
        "--bind",
        default="tcp://127.0.0.1:5557",
        metavar="ADDR",
        help="where subscribers connect (tcp://127.0.0.1:5557)",
    )
    p.add_argument(
        "--sndhwm",
        type=int,
        default=10000,
        metavar="N",
        help="messages queued per subscriber before it misses some (10000)",
    )
    p.set_defaults(run=_cmd_proxy)

    from motiond.daemon.config import add_arguments

    p = sub.add_parser(
        "serve",
        help="run the recogniser daemon",
        description="Receive skeleton frames over ZeroMQ, classify windows with a model bundle "
        "and publish predictions; /metrics, /healthz and /readyz over HTTP. SIGTERM stops, "
        "SIGHUP reloads the bundle. Settings: --config FILE, $MOTIOND_<NAME>, then flags "
        "(docs/configuration.md).",
    )
    add_arguments(p)
    p.set_defaults(run=_cmd_serve)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``motiond`` console command."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.run(args)
    except MotiondError as exc:
        print(f"motiond {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `motiond describe ... | head`
        return 0
    except OSError as exc:  # a file named on the command line is missing or unreadable
        print(f"motiond {args.command}: error: {exc}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    raise SystemExit(main())
