"""``hydra-env bench``: the benchmark's sweeps run on the process or Ray engine, tables and plots written."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from hydra_env.cli.help import _command, _device, _positive_int, flag_text


def _csv(kind):  # noqa: ANN001, ANN202
    def parse(text: str):  # noqa: ANN202
        try:
            return tuple(kind(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {kind.__name__} values; got {text!r}") from None

    return parse


_ASCII_INT = re.compile(r"-?[0-9]{1,30}")
"""An integer as the grid flags take it: ASCII digits only (``int()`` would also read ``'١٢'`` as 12)."""


def _grid_int(key: str):  # noqa: ANN202
    """The type of a grid flag (``--worlds``, ``--seeds``, ``--frames``, ``--first-world``): an integer of
    ASCII digits within the sweep's bound of ``key`` (:func:`hydra_env.bench.sweep.bound_error`),
    checked before anything is built from it."""

    def parse(text: str) -> int:
        from hydra_env.bench.sweep import bound_error

        if _ASCII_INT.fullmatch(text.strip()) is None:
            raise argparse.ArgumentTypeError(f"expected an integer (ASCII digits); got {text[:40]!r}")
        value = int(text)
        error = bound_error(key, value)
        if error is not None:
            raise argparse.ArgumentTypeError(f"--{key.replace('_', '-')} {error}; got {value}")
        return value

    parse.__name__ = key
    return parse


def _worlds(text: str) -> int:
    """``--worlds N``: 1 <= N <= MAX_WORLDS world seeds, none of them a training, validation or tuning
    seed (the bound is checked before the seeds are listed)."""
    from hydra_env.bench.runner import world_seeds

    value = _grid_int("worlds")(text)
    try:
        world_seeds(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def _cmd_bench(args: argparse.Namespace) -> int:
    """``hydra-env bench``: a shipped experiment or a sweep file, its flags overriding, run on the
    process or Ray engine with one result file per job under ``--out`` (``--resume`` reuses them)."""
    import shlex
    import time
    from dataclasses import replace

    from tqdm.auto import tqdm

    from hydra_env.bench import runner
    from hydra_env.bench.engines import make_engine
    from hydra_env.bench.experiments import EXPERIMENTS, sweep_jobs
    from hydra_env.bench.report import report_markdown, write_outputs
    from hydra_env.bench.store import JobStore
    from hydra_env.bench.sweep import load_sweep

    base = load_sweep(args.sweep, args.allow_module) if args.sweep is not None else EXPERIMENTS[args.experiment]
    exp = replace(base, presets=args.preset or base.presets, policies=tuple(args.policies or base.policies),
                  noises=args.noise if args.noise is not None else base.noises,
                  seeds=args.seeds or base.seeds, frames=(args.frames,) if args.frames else base.frames,
                  worlds=args.worlds or base.worlds,
                  first_world=args.first_world if args.first_world is not None else base.first_world,
                  fusion=args.fusion if args.fusion is not None else base.fusion,
                  collaborators=args.collaborators if args.collaborators is not None else base.collaborators)
    runner.world_seeds(exp.worlds, exp.first_world)  # a clear error before any work
    if args.data is not None:
        exp, data = _recorded_sweep(exp, args)
        jobs = [replace(j, data=data) for j in sweep_jobs(exp, allow_modules=args.allow_module)]
    else:
        jobs = sweep_jobs(exp, allow_modules=args.allow_module)
    if args.device != "cpu":  # every job's envs on the device (EnvConfig.device); refused now if torch cannot use it
        from hydra_env.perception.device import resolve_device

        resolve_device(args.device)
        jobs = [replace(j, overrides=(*j.overrides, ("device", args.device))) for j in jobs]
    store = JobStore(Path(args.out))
    store.check_out()  # a run refused for its --out is refused before the engine starts, changing nothing
    engine = make_engine(args.engine, args.workers, args.address, args.ship_package)
    command = "hydra-env " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.command_line is None else args.command_line
    print(f"bench {exp.name}: {len(jobs)} jobs (episodes) x {len(exp.policies)} policies ({', '.join(exp.presets)}; "
          f"noise {', '.join(f'{n:g}' for n in exp.noises)}; "
          + (f"{exp.seeds} sequences of {args.data}" if args.data is not None else f"{exp.worlds} worlds x {exp.seeds} seeds")
          + " x "
          f"{'/'.join(map(str, exp.frames))} frames) on {args.workers} worker(s), {engine.name} engine"
          + (f" at {args.address}" if args.address else ""))
    for line in _plugin_lines(exp):
        print(line)
    t0 = time.time()
    bar = tqdm(total=len(jobs), desc="jobs", unit="job", disable=args.quiet)  # ETA in jobs
    sweep_run = {}

    def planned(run, pending: int) -> None:  # noqa: ANN001 - a driver.SweepRun, filled in as jobs complete
        sweep_run["run"] = run
        for line in run.bad:
            print(line, file=sys.stderr)
        if args.resume:
            print(f"resume: {len(run.reused)} of {len(jobs)} jobs complete in {args.out / 'jobs'}; running {pending}")
        bar.reset(total=pending)

    with bar:
        results = runner.run_jobs(jobs, args.workers, progress=bar.update, engine=engine,
                                  store=store, resume=args.resume, on_plan=planned,
                                  command=command)
    summary = write_outputs(results, Path(args.out), command, resamples=args.bootstrap)
    print(report_markdown(summary))
    run = sweep_run.get("run")
    if run is not None:
        print(f"jobs: {len(run.ran)} run, {len(run.reused)} reused; {run.cost_summary()}")
    print(f"wrote {args.out}/results.json, results.csv, report.md, plots and jobs/ in {time.time() - t0:.0f} s")
    return 0


def _plugin_lines(exp) -> list[str]:  # noqa: ANN001 - a Sweep
    """What the run's plug-ins are, one line each (the installed entry point's target, or the module
    named): what the tables' ``fusion=`` and ``kinds=`` tags stand for."""
    from hydra_env.core.plugins import is_plugin_model, plugin_target
    from hydra_env.perception.plugin_models import plugins

    out = []
    named = [("fusion operator", f) for f in exp.fusion if f != "default"]
    named += [("detector", plugin_target(m)) for m in dict.fromkeys(exp.collaborators) if is_plugin_model(m)]
    for kind, name in named:
        target = plugins(kind).get(name, name)
        out.append(f"plug-in {kind} {name!r}: {target}")
    return out


def _recorded_sweep(exp, args: argparse.Namespace):  # noqa: ANN001, ANN202
    """``bench --data``: the sweep on a recorded dataset, read once here for a clear error before
    any work. Episodes are the dataset's sequences (``--seeds`` of them, default all) in one "world";
    frames are capped by the shortest sequence; presets that generate their own scenes are refused."""
    from dataclasses import replace

    from hydra_env.bench.jobs import BENCH_DATA_SEED, recorded_source

    generated = sorted(set(exp.presets) & {"scalability"})
    if generated:
        raise ValueError(f"--data: preset(s) {generated} generate their own scenes (more CAVs than recorded data "
                         "holds); use arch, latent, churn, heldout or homogeneous")
    data = (str(Path(args.data).resolve()), args.format, args.split)
    source = recorded_source(data)
    seeds = args.seeds or source.num_sequences
    if seeds > source.num_sequences:
        raise ValueError(f"--seeds {seeds}: the {args.format} dataset {args.data} (split {args.split}) holds "
                         f"{source.num_sequences} sequence(s)")
    frames = tuple(sorted({min(f, source.num_frames) for f in exp.frames}))
    return replace(exp, seeds=seeds, frames=frames, worlds=1, first_world=BENCH_DATA_SEED), data


def _experiment_default(field: str, limit: int | None = None) -> str:
    """``(default: ...)`` for a bench flag left at None: each experiment's own value of ``field``,
    experiments sharing a value grouped (the first ``limit`` groups only, when given)."""
    from hydra_env.bench.experiments import EXPERIMENTS

    groups: dict[str, list[str]] = {}
    for name, exp in EXPERIMENTS.items():
        groups.setdefault(flag_text(getattr(exp, field), " " if field == "policies" else ","), []).append(name)
    shown = list(groups.items())[:limit]
    if len(groups) == 1:
        return f"(default: the experiment's, {shown[0][0]} for all)"
    more = "; ..." if len(shown) < len(groups) else ""
    return ("(default: the experiment's: " + "; ".join(f"{v} for {', '.join(n)}" for v, n in shown) + more
            + ")").replace("%", "%%")


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``bench`` to ``sub``."""
    from hydra_env.bench.experiments import EXPERIMENTS
    from hydra_env.bench.sweep import MAX_SEEDS, MAX_WORLDS

    bench = _command(sub,
        "bench", help="run fusion policies on the benchmark and write the paper's tables and plots",
        description="Policies x presets x pose noise x worlds x seeds on the embedded synthetic worlds; prints the "
                    "paper-format tables with 95% episode-bootstrap intervals and writes results.json, results.csv, "
                    "differences.csv, report.md and plots to --out. "
                    "Experiments: " + "; ".join(f"{k}: {e.description}" for k, e in EXPERIMENTS.items()))
    source = bench.add_mutually_exclusive_group()
    source.add_argument("--experiment", choices=sorted(EXPERIMENTS), default="main",
                        help="built-in experiment (a sweep file shipped in hydra_env/bench/sweeps/) whose settings "
                             "the other flags override")
    source.add_argument("--sweep", type=Path, default=None, metavar="FILE",
                        help="sweep file (TOML grid of presets, policies, noises, worlds, seeds, frames, churn "
                             "settings; see hydra_env/bench/sweep.py) instead of --experiment; the other flags "
                             "override it")
    bench.add_argument("--preset", type=_csv(str), default=None,
                       help="comma-separated presets (arch, latent, churn; heldout, scalability) "
                            + _experiment_default("presets"))
    bench.add_argument("--policies", nargs="+", default=None,
                       help="policy names (no_fusion late intermediate metadata coalign hydra ..., or a plugin's "
                            "entry point of group hydra_env.policies), NAME(k=v) or module:Class(k=v) of a module "
                            "given with --allow-module " + _experiment_default("policies", limit=1))
    bench.add_argument("--allow-module", action="append", default=[], metavar="MODULE",
                       help="allow --policies module:Class(...), --fusion and --collaborators plugin:module:factory "
                            "from MODULE (exact dotted name; repeatable); no other module is imported, and Class "
                            "must implement FusionPolicy")
    bench.add_argument("--fusion", type=_csv(str), default=None, metavar="NAME[,NAME]",
                       help="the ego's stage-1 fusion operators, a grid axis (tag fusion=NAME): 'default' (the ego "
                            "model's own fusion net) or a fusion-operator plug-in, an entry point of group "
                            "hydra_env.fusion (docs/plugins.md) (default: the sweep's, none for the built-in ones)")
    bench.add_argument("--collaborators", type=_csv(str), default=None, metavar="MODEL[,MODEL]",
                       help="the collaborators of every arch / latent episode, in join order: zoo model names or "
                            "plugin:NAME detector plug-ins of group hydra_env.detectors (tag kinds=...; default: "
                            "the presets' own)")
    bench.add_argument("--noise", type=_csv(float), default=None,
                       help="comma-separated pose noise sigmas, e.g. 0,0.4 " + _experiment_default("noises"))
    bench.add_argument("--first-world", type=_grid_int("first_world"), default=None,
                       help="dataset seed of the first world (default: the sweep's, 4242 for every built-in "
                       "experiment; 7001 plays the held-out worlds 7001, 7002, ... on which docs/results.md checks "
                       "the acceptance figures)")
    bench.add_argument("--worlds", type=_worlds, default=None,
                       help=f"world seeds per setting (at most {MAX_WORLDS}): dataset seeds 4242, 4243, ..., which "
                            "must not reach a training or tuning seed " + _experiment_default("worlds"))
    bench.add_argument("--seeds", type=_grid_int("seeds"), default=None,
                       help=f"episodes (sequences) per world (at most {MAX_SEEDS}) " + _experiment_default("seeds"))
    bench.add_argument("--bootstrap", type=_positive_int, default=1000,
                       help="bootstrap resamples of the episodes for every AP's 95%% interval")
    bench.add_argument("--frames", type=_grid_int("frames"), default=None,
                       help="frames per episode " + _experiment_default("frames"))
    bench.add_argument("--workers", type=_positive_int, default=2,
                       help="worker processes (process engine), or the CPUs of the local Ray cluster the ray "
                            "engine starts when no --address is given")
    bench.add_argument("--engine", choices=("process", "ray"), default="process",
                       help="where jobs run: a local process pool, or one Ray task per job (needs the ray extra: "
                            "pip install -e '.[ray]')")
    bench.add_argument("--address", default=None, metavar="ADDR",
                       help="with --engine ray: the cluster to join ('auto' for the one 'ray start' runs here, or "
                            "HOST:PORT); default: start a local cluster of --workers CPUs")
    bench.add_argument("--ship-package", action="store_true",
                       help="with --engine ray: upload hydra_env and policies to the workers in Ray's "
                            "runtime environment, for nodes that do not have hydra-env installed")
    bench.add_argument("--data", type=Path, default=None, metavar="ROOT",
                       help="play a recorded dataset at ROOT instead of the generated worlds: every sequence (or "
                            "--seeds of them) is an episode, --worlds and --first-world do not apply (needs the "
                            "datasets extra; docs/datasets.md)")
    from hydra_env.data.formats import FORMATS

    bench.add_argument("--format", choices=FORMATS, default="opv2v", help="layout of --data")
    bench.add_argument("--split", default="test", help="with an OPV2V-family --data: the split folder played")
    bench.add_argument("--out", type=Path, default=Path("out/bench"),
                       help="output folder: tables, plots, manifest.json and one result file per job in jobs/")
    bench.add_argument("--resume", action="store_true",
                       help="reuse the valid job files in --out/jobs of the same settings (a bad one is reported "
                            "and recomputed) and run only the missing jobs")
    bench.add_argument("--device", default="cpu", type=_device,
                       help="where every env's models run (EnvConfig.device: cpu, cuda or cuda:N); a device torch "
                            "cannot use is refused before any job runs")
    bench.add_argument("--quiet", action="store_true", help="no progress bar")
    bench.set_defaults(func=_cmd_bench, command_line=None)
