"""The ``hydra-env`` command: datasets and frames, detector training and the zoo, the benchmark.

One module per command group registers its subcommands (:mod:`.data`, :mod:`.train`,
:mod:`.baselines`, :mod:`.bench`, :mod:`.zoo`, :mod:`.cache`; shared help formatting and argument types in
:mod:`.help`). Each subcommand lives in a small ``_cmd_*`` function; heavy imports happen inside
them, and the group modules are imported by :func:`build_parser`, so that ``hydra-env --help``
stays instant and importing :mod:`hydra_env.cli.help` stays light.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from hydra_env.cli.help import DefaultsHelpFormatter
from hydra_env.core.version import __version__
from hydra_env.runtime import tune_allocator

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``hydra-env`` (exposed for tests and docs)."""
    from hydra_env.cli import baselines, bench, cache, data, train, zoo

    parser = argparse.ArgumentParser(
        prog="hydra-env",
        description="hydra-env: a PettingZoo benchmark for heterogeneous collaborative perception.",
        epilog="Run 'hydra-env COMMAND --help' for a command's options.",
        formatter_class=DefaultsHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}",
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                help="the command to run, one of:")
    # in the order that ``hydra-env --help`` lists them
    data.add_make_dataset(sub)
    data.add_show_frame(sub)
    train.add_train(sub)
    data.add_export(sub)
    train.add_train_zoo(sub)
    baselines.add_commands(sub)  # train-aligner, train-e2e, train-baselines
    bench.add_commands(sub)
    zoo.add_commands(sub)  # eval-zoo, zoo
    cache.add_commands(sub)  # cache build | info | verify
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``hydra-env`` console script; returns the exit status."""
    tune_allocator()  # the detectors' speed-up (hydra_env/runtime.py)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, KeyError, IndexError, OSError, RuntimeError) as exc:
        print(f"hydra-env {args.command}: error: {exc}", file=sys.stderr)
        return 2
