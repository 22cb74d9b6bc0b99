"""``hydra-env zoo`` and ``eval-zoo``: the model zoo listed with its cards, its acceptance figures measured."""

from __future__ import annotations

import argparse
from pathlib import Path

from hydra_env.cli.help import _command, _positive_int


def _cmd_eval_zoo(args: argparse.Namespace) -> int:
    from hydra_env.perception import zoo
    from hydra_env.training.evaluate import fusion_gain, local_decoding_ap

    ego = zoo.load_collaborative(args.ego, args.zoo_dir)
    senders = args.senders or [n for n in zoo.available(args.zoo_dir)]
    print(f"local decoding by {args.ego}'s collaborative path, vehicle AP@0.5 on held-out views of each sender:")
    print(f"{'sender':<16}{'views':>6}{'own boxes':>11}{'local decoding':>16}")
    for r in local_decoding_ap(ego, senders, max_views=args.views, root=args.zoo_dir):
        fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
        print(f"{r.sender:<16}{r.views:>6}{fmt(r.own_ap):>11}{fmt(r.local_ap):>16}")
    if args.no_fusion:
        return 0
    alone, fused, n = fusion_gain(ego, k=args.collaborators)
    print(f"\nfusion, ego + {args.collaborators} H_P collaborators, clean poses, {n} held-out groups where "
          "collaborators see objects the ego cannot:")
    print(alone.format("ego alone"))
    print(fused.format("fused"))
    gain = (fused.get(0.5) or 0.0) - (alone.get(0.5) or 0.0)
    print(f"total AP@0.5 gain: {gain:+.3f}")
    return 0


def _cmd_zoo(args: argparse.Namespace) -> int:
    from hydra_env.perception.zoo import ZOO_SPECS, available, card

    present = available(args.zoo_dir)
    print(f"{'model':<16}{'arch':<14}{'domain':<8}{'params':>8}  {'fusion':<7}validation AP (held-out split)")
    for name in sorted(set(ZOO_SPECS) | set(present)):
        if name not in present:
            spec = ZOO_SPECS[name]
            print(f"{name:<16}{spec.arch:<14}{spec.domain:<8}{'-':>8}  {'-':<7}not trained yet: hydra-env train-zoo --only {name}")
            continue
        c = card(name, args.zoo_dir)
        ap = c.validation_ap.get("ap", {})
        cells = [f"{cls}@{iou}={ap[iou][cls]:.3f}" for iou, cls in (("0.5", "vehicle"), ("0.5", "truck"),
                                                                   ("0.3", "pedestrian"), ("0.7", "total"))
                 if ap.get(iou, {}).get(cls) is not None]
        fusion = "yes" if c.collaborative else "no"
        print(f"{name:<16}{c.info.arch:<14}{c.info.domain:<8}{c.num_parameters:>8}  {fusion:<7}{'  '.join(cells)}")
    from hydra_env.perception.aligner_zoo import aligner_card, available_aligners

    aligners = available_aligners(args.zoo_dir)
    if aligners:
        print(f"\n{'aligner':<22}{'method':<8}{'sender':<16}{'receiver':<14}{'steps':>6}{'minutes':>9}  "
              "aligned / H_P local decoding AP@0.5")
    for name in aligners:
        a = aligner_card(name, args.zoo_dir)
        ratio = a.validation.get("aligned_over_h_p", {}).get("0.5")
        steps = a.total_steps if "steps" in a.training else "-"  # every stage of a chained aligner
        minutes = a.total_minutes if "train_minutes" in a.training else "-"
        print(f"{name:<22}{a.method:<8}{a.sender:<16}{a.receiver:<14}{steps:>6}"
              f"{minutes:>9}  {'-' if ratio is None else f'{ratio:.3f}'}")
    for line in plugin_listing():
        print(line)
    return 0


def plugin_listing() -> list[str]:
    """The installed plug-ins (entry points of ``hydra_env.detectors``, ``hydra_env.fusion`` and
    ``hydra_env.policies``) with how a config names each, read from package metadata: nothing is
    imported, so a listed plug-in is checked only when an env or a bench loads it."""
    from hydra_env.bench.policy_strings import ENTRY_POINT_GROUP
    from hydra_env.core.plugins import PLUGIN_MODEL_PREFIX, installed
    from hydra_env.perception.plugin_models import DETECTOR_GROUP, FUSION_GROUP

    groups = ((DETECTOR_GROUP, "AgentSpec / --collaborators", PLUGIN_MODEL_PREFIX),
              (FUSION_GROUP, "EnvConfig.fusion_operator / --fusion", ""),
              (ENTRY_POINT_GROUP, "--policies", ""))
    rows = [(f"{prefix}{name}", group, target, how) for group, how, prefix in groups
            for name, target in sorted(installed(group).items())]
    if not rows:
        return ["\nplug-ins: none installed (docs/plugins.md: entry points of hydra_env.detectors, hydra_env.fusion, "
                "hydra_env.policies)"]
    out = [f"\n{'plug-in':<22}{'group':<22}{'target':<48}named in"]
    out += [f"{name:<22}{group:<22}{target:<48}{how}" for name, group, target, how in rows]
    return out


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Add ``eval-zoo`` and ``zoo`` to ``sub``."""
    ev = _command(sub, "eval-zoo", help="measure local decoding and fusion gain of the zoo (held-out split)",
                        description="The perception acceptance figures: local decoding AP per sender, fusion gain.")
    ev.add_argument("--ego", default="pp-d0-s0", help="the ego's collaborative model")
    ev.add_argument("--senders", nargs="+", default=None, help="sender models (default: the whole zoo)")
    ev.add_argument("--views", type=_positive_int, default=40, help="held-out views per sender")
    ev.add_argument("--collaborators", type=_positive_int, default=2, help="H_P collaborators fused")
    ev.add_argument("--no-fusion", action="store_true", help="local decoding only (skip the fusion-gain groups)")
    ev.add_argument("--zoo-dir", type=Path, default=None, help="zoo folder (default: the package's)")
    ev.set_defaults(func=_cmd_eval_zoo)

    zoo_cmd = _command(sub, "zoo", help="list the model zoo with each model's validation AP, and the plug-ins",
                             description="List the shipped detectors (and the ones not trained yet) with their cards, the "
                                         "trained aligners, and the installed plug-ins (not imported).")
    zoo_cmd.add_argument("--zoo-dir", type=Path, default=None, help="zoo folder (default: the package's)")
    zoo_cmd.set_defaults(func=_cmd_zoo)
