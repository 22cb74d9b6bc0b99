"""``hydra-env make-dataset``, ``show-frame`` and ``export``: synthetic datasets and frames on disk."""

from __future__ import annotations

import argparse
from pathlib import Path

from hydra_env.cli.help import _command, _domains, _non_negative_int, _positive_int


def _cmd_make_dataset(args: argparse.Namespace) -> int:
    from hydra_env.data.storage import write_dataset
    from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

    config = DatasetConfig(
        seed=args.seed, num_sequences=args.sequences, num_frames=args.frames, domains=args.domains
    )
    index = write_dataset(SyntheticDataset(config), args.out, progress=not args.quiet, overwrite=args.overwrite)
    print(f"wrote {config.num_sequences} x {config.num_frames} frames ({', '.join(config.domains)}) -> {index}")
    return 0


def _cmd_show_frame(args: argparse.Namespace) -> int:
    from hydra_env.data import DiskDataset
    from hydra_env.data.render import render_frame
    from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

    if args.data is not None:
        dataset = DiskDataset(args.data)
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


def _cmd_export(args: argparse.Namespace) -> int:
    """``hydra-env export``: synthetic sequences written in a recorded dataset's layout (fixtures of
    the real format for tests and users; ``docs/datasets.md``)."""
    from dataclasses import replace

    from hydra_env.data.formats import export_dataset
    from hydra_env.data.synthetic import DatasetConfig, SyntheticDataset

    config = DatasetConfig(seed=args.seed, num_sequences=args.sequences, num_frames=args.frames, domains=(args.domain,))
    options: dict = {"domain": args.domain, "overwrite": args.overwrite, "progress": not args.quiet,
                     "hit_ids": not args.no_hit_ids}
    if args.format == "dair":  # every DAIR-V2X-C pair needs a roadside unit: generate junctions with RSUs
        config = replace(config, scenario=replace(config.scenario, layout_kind="intersection", num_rsus=(1, 2)))
    else:
        options["split"] = args.split
        options["max_cav"] = args.max_cav or None
    out = export_dataset(SyntheticDataset(config), args.out, args.format, **options)
    where = f"{out}/{args.split}" if args.format == "opv2v" else str(out)
    print(f"exported {config.num_sequences} x {config.num_frames} frames ({args.domain}) in the {args.format} layout -> {where}")
    return 0


def add_make_dataset(sub: argparse._SubParsersAction) -> None:
    """Add ``make-dataset`` to ``sub``."""
    make = _command(sub,
        "make-dataset",
        help="generate synthetic sequences and write them to disk",
        description="Generate synthetic sequences (roads, traffic, clutter, per-agent LiDAR) and write "
        "one compressed .npz per frame plus index.json to --out: all or nothing (written to a temp folder "
        "beside --out and renamed into place; a concurrent writer of the same folder fails).",
    )
    make.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    make.add_argument("--sequences", type=_positive_int, default=4, help="number of sequences")
    make.add_argument("--frames", type=_positive_int, default=50, help="frames per sequence at 10 Hz")
    make.add_argument("--seed", type=_non_negative_int, default=0, help="dataset seed")
    make.add_argument("--domains", type=_domains, default=("d0",),
                      help="comma-separated sensor domains to scan every agent in (default: d0)")
    make.add_argument("--overwrite", action="store_true",
                      help="replace an existing dataset in --out whole (without it, a non-empty --out is refused)")
    make.add_argument("--quiet", action="store_true", help="no progress bar")
    make.set_defaults(func=_cmd_make_dataset)


def add_show_frame(sub: argparse._SubParsersAction) -> None:
    """Add ``show-frame`` to ``sub``."""
    show = _command(sub,
        "show-frame",
        help="render one frame's bird's-eye view to a PNG",
        description="Render one frame: roads, clutter, ground-truth boxes, every agent's point cloud and "
        "pose. Reads --data if given, otherwise generates the frame from --seed.",
    )
    show.add_argument("--data", type=Path, default=None, help="dataset folder written by make-dataset")
    show.add_argument("--seed", type=_non_negative_int, default=0, help="seed when generating (no --data)")
    show.add_argument("--sequence", type=_non_negative_int, default=0, help="sequence index")
    show.add_argument("--frame", type=_non_negative_int, default=0, help="frame index")
    show.add_argument("--domain", default="d0", help="sensor domain of the point clouds")
    show.add_argument("--extent", type=float, default=60.0, help="half-width of the view around the ego, metres")
    show.add_argument("--out", type=Path, default=Path("frame.png"), help="PNG path")
    show.set_defaults(func=_cmd_show_frame)


def add_export(sub: argparse._SubParsersAction) -> None:
    """Add ``export`` to ``sub``."""
    export = _command(sub,
        "export",
        help="write synthetic sequences in the OPV2V or DAIR-V2X-C layout",
        description="Generate synthetic sequences and write them in a recorded dataset's layout (all or nothing): "
        "opv2v: <out>/<split>/<scenario>/<agent>/<frame>.yaml + .pcd; dair: cooperative/, vehicle-side/, "
        "infrastructure-side/ (junctions with a roadside unit). Point clouds carry an extra hit_id field unless "
        "--no-hit-ids, so the env on the copy gives the same rewards as on the generated world. Needs the "
        "datasets extra (pip install -e '.[datasets]'); see docs/datasets.md.",
    )
    export.add_argument("--format", choices=("opv2v", "dair"), required=True, help="layout to write")
    export.add_argument("--out", type=Path, required=True, help="output folder (created; an earlier export there "
                        "is replaced only with --overwrite)")
    export.add_argument("--split", choices=("train", "validate", "test"), default="test",
                        help="opv2v: the split folder to write")
    export.add_argument("--sequences", type=_positive_int, default=2, help="number of sequences")
    export.add_argument("--frames", type=_positive_int, default=20, help="frames per sequence at 10 Hz")
    export.add_argument("--seed", type=_non_negative_int, default=0, help="dataset seed")
    export.add_argument("--domain", type=lambda t: _domains(t)[0], default="d0", help="sensor domain of the scans")
    export.add_argument("--no-hit-ids", action="store_true",
                        help="leave out the hit_id point field (the reader then counts points inside boxes)")
    export.add_argument("--max-cav", type=_non_negative_int, default=5,
                        help="opv2v: agents per scenario at most, chosen so that OpenCOOD / HEAL (max_cav: 5) read "
                             "the same ego and agents, the roadside unit kept (0: every agent)")
    export.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    export.add_argument("--quiet", action="store_true", help="no progress bar")
    export.set_defaults(func=_cmd_export)
