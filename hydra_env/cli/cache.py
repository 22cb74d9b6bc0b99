"""``hydra-env cache build | info | verify``: the message store (docs/design.md, "The message store").

``build`` computes the action-independent products of a generated world's frames (every agent's
detector message, the ego's local decodings, confidences, hit counts) once and writes them as a
store that ``EnvConfig.message_store`` reads by memory map; ``info`` prints what a store holds and
what it was built for; ``verify`` hashes every file of it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hydra_env.cli.help import _command, _device, _domains, _non_negative_int, _positive_int

_DEFAULT_PRESET = "latent"
# EnvConfig's and config.PRESETS' values, spelt out so that building the parser imports no torch
# (tests/test_message_store.py checks they agree)
PRESET_NAMES = ("arch", "attack", "churn", "latent")
DEFAULTS = {"ego_model": "pp-d0-s0", "score_threshold": 0.1, "comm_range": 70.0}


def _member(text: str) -> tuple[str, str | None]:
    """``NAME`` or ``NAME@DOMAIN`` (a zoo model, on its training domain unless one is named)."""
    from hydra_env.core.names import is_model_name

    name, _, domain = text.partition("@")
    if not is_model_name(name) or (domain and "@" in domain):
        raise argparse.ArgumentTypeError(f"not a zoo model name (NAME or NAME@DOMAIN): {text!r}")
    return name, domain or None


def _build_config(args: argparse.Namespace, preset: str):  # noqa: ANN202 - an EnvConfig (imported lazily)
    from hydra_env.config import make_config
    from hydra_env.data import DatasetConfig

    dataset = DatasetConfig(seed=args.seed, num_sequences=args.sequences, num_frames=args.frames, domains=args.domains)
    return make_config(preset, 0.0, dataset=dataset, ego_model=args.ego_model, score_threshold=args.score_threshold,
                       comm_range=args.comm_range, zoo_dir=None if args.zoo_dir is None else str(args.zoo_dir),
                       feature_aligners=tuple(args.aligner), device=args.device)


def _cmd_build(args: argparse.Namespace) -> int:
    from hydra_env.env.store_build import _cache_for, plan_message_store, store_members, write_message_store
    from hydra_env.perception import zoo

    presets = args.preset or ([] if args.model else [_DEFAULT_PRESET])
    config = _build_config(args, presets[0] if presets else _DEFAULT_PRESET)
    members: dict[tuple[str, str], None] = {}
    for preset in presets:
        members.update(dict.fromkeys(store_members(_build_config(args, preset))))
    for name, domain in args.model:
        members[(name, domain or zoo.card(name, config.zoo_dir).info.domain)] = None
    cache = _cache_for(config)
    plan = plan_message_store(config, tuple(members), args.only_sequence or None, args.first_frames, args.agents,
                              not args.no_confidence, cache)
    data = config.dataset
    print(f"message store of world seed {data.seed} ({data.num_sequences} sequences x {data.num_frames} frames, "
          f"{', '.join(data.domains)}), ego {config.ego_model}, for {', '.join(presets) or 'the models named'}:")
    print(plan.describe())
    if args.dry_run:
        return 0
    out = write_message_store(plan, args.out, overwrite=args.overwrite, progress=not args.quiet, cache=cache)
    print(f"wrote {plan.rows} rows of {len(plan.frames)} frames -> {out}")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    from hydra_env.core.files import describe_size
    from hydra_env.env.message_store import MessageStore

    store = MessageStore(args.path)
    fp = store.fingerprint
    data = fp.source.get("dataset", {})
    print(f"message store {store.root}: {describe_size(store.nbytes)} in {len(store.files)} files, "
          f"{len(store.frames())} frames")
    print(f"  world: {fp.source.get('kind')} seed {data.get('seed')}, {data.get('num_sequences')} sequences x "
          f"{data.get('num_frames')} frames, domains {data.get('domains')} (DatasetConfig sha256 "
          f"{str(fp.source.get('sha256'))[:12]}...)")
    print(f"  ego {fp.ego_model} (card {fp.ego_sha256[:12]}...), score_threshold {fp.score_threshold}, "
          f"aligners {[a for a, _ in fp.aligners] or 'none'}, torch {fp.torch}")
    sequences = sorted({s for s, _ in store.frames()})
    print(f"  sequences {sequences}; built {store.built}")
    print(f"  {'group':<24}{'rows':>7}  {'map':<16}{'confidence':<12}card sha256")
    for g in store.groups_info:
        print(f"  {g.model + '@' + g.domain:<24}{g.rows:>7}  {'x'.join(map(str, g.map_shape)):<16}"
              f"{'yes' if g.confidence else 'no':<12}{g.model_sha256[:12]}...")
    print(f"  hit counts: {store.hit_domains()} rows by domain")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from hydra_env.core.files import describe_size
    from hydra_env.env.message_store import MessageStore

    store = MessageStore(args.path)
    checked = store.verify(lambda names: tqdm(list(names), desc="files", unit="file", disable=args.quiet))
    print(f"ok: {store.root}: {len(store.files)} files, {describe_size(checked)}, every sha256 and map row matches")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``cache`` (with ``build``, ``info``, ``verify``) to ``sub``."""
    cache = _command(sub, "cache", help="build, inspect and verify a message store (precomputed messages)",
                     description="A message store holds each frame's action-independent products (detector "
                                 "messages, local decodings, hit counts), read by memory map when "
                                 "EnvConfig.message_store names it.")
    groups = cache.add_subparsers(dest="cache_command", required=True, metavar="ACTION",
                                  help="what to do with a store, one of:")
    build = _command(groups, "build", help="compute and write a store for a generated world",
                     description="Compute every agent's message, the ego's local decodings and hit counts of a "
                                 "generated world once, and write them atomically as a store. The world options "
                                 "match policies.train_router (seed 0, 4 sequences, 50 frames, d0,d1,d2); for the "
                                 "bench's world W, S seeds and F frames: --seed W --sequences S --frames F.")
    build.add_argument("--out", type=Path, required=True, help="store folder (created; a store there is replaced "
                                                               "only with --overwrite)")
    build.add_argument("--preset", action="append", choices=PRESET_NAMES, default=[],
                       help=f"store what this preset's agents can send (repeatable; default: {_DEFAULT_PRESET} "
                            "unless --model is given)")
    build.add_argument("--model", action="append", type=_member, default=[], metavar="NAME[@DOMAIN]",
                       help="also store this zoo model's messages, on DOMAIN or its training domain (repeatable)")
    build.add_argument("--seed", type=_non_negative_int, default=0, help="world seed (DatasetConfig.seed)")
    build.add_argument("--sequences", type=_positive_int, default=4, help="sequences of the world")
    build.add_argument("--frames", type=_positive_int, default=50, help="frames per sequence")
    build.add_argument("--domains", type=_domains, default=("d0", "d1", "d2"),
                       help="sensor domains the world scans, comma-separated (default: d0,d1,d2)")
    build.add_argument("--only-sequence", action="append", type=_non_negative_int, default=[],
                       help="store only this sequence (repeatable; default: all)")
    build.add_argument("--first-frames", type=_positive_int, default=None,
                       help="store only the first N frames of each sequence (default: all)")
    build.add_argument("--agents", choices=("range", "all"), default="range",
                       help="agent rows stored: those within comm range at that frame or earlier in the sequence "
                            "(what churn and the presets can bind), or all")
    build.add_argument("--ego-model", default=DEFAULTS["ego_model"], help="the ego's zoo model")
    build.add_argument("--score-threshold", type=float, default=DEFAULTS["score_threshold"],
                       help="EnvConfig.score_threshold the boxes are decoded at")
    build.add_argument("--comm-range", type=float, default=DEFAULTS["comm_range"],
                       help="EnvConfig.comm_range of the agents rule, metres")
    build.add_argument("--aligner", action="append", default=[], help="EnvConfig.feature_aligners (repeatable)")
    build.add_argument("--zoo-dir", type=Path, default=None, help="zoo folder (default: the package's)")
    build.add_argument("--no-confidence", action="store_true",
                       help="leave out the senders' confidence maps (only sparse feature codecs read them)")
    build.add_argument("--device", default="cpu", type=_device,
                       help="where the models run (cpu, cuda or cuda:N): the store then serves envs of that device "
                            "type only, whose last bits it holds")
    build.add_argument("--dry-run", action="store_true", help="print the plan and its size, write nothing")
    build.add_argument("--overwrite", action="store_true", help="replace a store already in --out")
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.set_defaults(func=_cmd_build)

    info = _command(groups, "info", help="print what a store holds and what it was built for",
                    description="The world, ego, threshold and torch a store was built for, its groups and sizes.")
    info.add_argument("path", type=Path, help="the store folder")
    info.set_defaults(func=_cmd_info)

    verify = _command(groups, "verify", help="hash every file of a store against its manifest",
                      description="Check every file's sha256 and every map row's; exit status 2 naming the first "
                                  "that differs.")
    verify.add_argument("path", type=Path, help="the store folder")
    verify.add_argument("--quiet", action="store_true", help="no progress bar")
    verify.set_defaults(func=_cmd_verify)
