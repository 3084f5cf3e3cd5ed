"""The ``motiond`` command line: one command, one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from motiond import __version__
from motiond.errors import MotiondError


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
    return code


if __name__ == "__main__":
    raise SystemExit(main())
