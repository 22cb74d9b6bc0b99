"""The ``hydra-env`` command: dataset generation and frame rendering (later: training, benchmarks).

Each subcommand lives in a small ``_cmd_*`` function; heavy imports happen inside them so that
``hydra-env --help`` stays instant.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {value}")
    return value


def _domains(text: str) -> tuple[str, ...]:
    from hydra_env.world.domains import DOMAINS

    names = tuple(d.strip() for d in text.split(",") if d.strip())
    unknown = [d for d in names if d not in DOMAINS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown domain(s) {unknown or text!r}; valid: {sorted(DOMAINS)}")
    return names


def _cmd_make_dataset(args: argparse.Namespace) -> int:
    from hydra_env.data.storage import write_dataset
    from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

    config = DatasetConfig(
        seed=args.seed, num_sequences=args.sequences, num_frames=args.frames, domains=args.domains
    )
    index = write_dataset(SyntheticDataset(config), args.out, progress=not args.quiet)
    print(f"wrote {config.num_sequences} x {config.num_frames} frames ({', '.join(config.domains)}) -> {index}")
    return 0


def _cmd_show_frame(args: argparse.Namespace) -> int:
    from hydra_env.data.render import render_frame
    from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

    if args.data is not None:
        dataset = SyntheticDataset.from_disk(args.data)
    else:
        dataset = SyntheticDataset(
            DatasetConfig(seed=args.seed, num_sequences=args.sequence + 1, num_frames=args.frame + 1,
                          domains=(args.domain,))
        )
    frame = dataset.frame(args.sequence, args.frame)
    domain = args.domain if args.domain in frame.domains else frame.domains[0]
    out = render_frame(frame, dataset.layout(args.sequence), args.out, domain=domain, extent=args.extent)
    print(f"rendered sequence {args.sequence} frame {args.frame} ({domain}) -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hydra-env`` (exposed for tests and docs)."""
    parser = argparse.ArgumentParser(
        prog="hydra-env",
        description="hydra-env: a PettingZoo benchmark for heterogeneous collaborative perception.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    make = sub.add_parser(
        "make-dataset",
        help="generate synthetic sequences and write them to disk",
        description="Generate synthetic sequences (roads, traffic, clutter, per-agent LiDAR) and write "
        "one compressed .npz per frame plus index.json to --out.",
    )
    make.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    make.add_argument("--sequences", type=_positive_int, default=4, help="number of sequences (default 4)")
    make.add_argument("--frames", type=_positive_int, default=50, help="frames per sequence at 10 Hz (default 50)")
    make.add_argument("--seed", type=_non_negative_int, default=0, help="dataset seed (default 0)")
    make.add_argument("--domains", type=_domains, default=("d0",),
                      help="comma-separated sensor domains to scan every agent in (default d0)")
    make.add_argument("--quiet", action="store_true", help="no progress bar")
    make.set_defaults(func=_cmd_make_dataset)

    show = sub.add_parser(
        "show-frame",
        help="render one frame's bird's-eye view to a PNG",
        description="Render one frame: roads, clutter, ground-truth boxes, every agent's point cloud and "
        "pose. Reads --data if given, otherwise generates the frame from --seed.",
    )
    show.add_argument("--data", type=Path, default=None, help="dataset folder written by make-dataset")
    show.add_argument("--seed", type=_non_negative_int, default=0, help="seed when generating (no --data)")
    show.add_argument("--sequence", type=_non_negative_int, default=0, help="sequence index (default 0)")
    show.add_argument("--frame", type=_non_negative_int, default=0, help="frame index (default 0)")
    show.add_argument("--domain", default="d0", help="sensor domain of the point clouds (default d0)")
    show.add_argument("--extent", type=float, default=60.0, help="half-width of the view around the ego, metres")
    show.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG path (default frame.png)")
    show.set_defaults(func=_cmd_show_frame)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hydra-env`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, KeyError, IndexError, OSError, RuntimeError) as exc:
        print(f"hydra-env {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
