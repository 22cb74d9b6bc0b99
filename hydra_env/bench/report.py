"""Benchmark outputs: paper-format tables with intervals (Markdown, best in bold), JSON/CSV records, plots.

Every AP is printed as ``point [low, high]``: the point is the dataset-level AP over all frames of
the setting's episodes (HEAL protocol, global sort), the brackets its 95% episode-level bootstrap
percentile interval (:mod:`hydra_env.bench.intervals`). Paired differences between policies (each
minus ``late``, HyDRA minus each baseline) get the same treatment, marked ``*`` when the interval
excludes 0.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.core.classes import CLASS_NAMES
from hydra_env.bench.costs import training_costs
from hydra_env.bench.intervals import (BOOTSTRAP_LEVEL, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CellAP, Difference,
                                       cell_intervals, paired_differences)
from hydra_env.bench.runner import EpisodeResult, job_record
from hydra_env.metrics import EVAL_IOUS, APTable

__all__ = ["ap_records", "difference_records", "difference_table", "domain_score_table", "intermediate_shares",
           "markdown_table", "routing_accuracy", "summarise", "write_outputs"]

COLUMNS = (*CLASS_NAMES, "total")


def _cell(v: float | None, interval: tuple[float | None, float | None] | None = None) -> str:
    if v is None:
        return "-"
    if interval is None or interval[0] is None or interval[1] is None:
        return f"{v:.3f}"
    return f"{v:.3f} [{interval[0]:.3f}, {interval[1]:.3f}]"


def markdown_table(rows: dict[str, APTable], title: str = "", intervals: Mapping[str, CellAP] | None = None) -> str:
    """Rows = policies; columns = AP@0.3/0.5/0.7 x classes + total, each ``AP [low, high]`` when
    ``intervals`` (per row name) are given; the best point estimate of each column in bold."""
    head = "| Method | " + " | ".join(f"AP@{t:g} {c}" for t in EVAL_IOUS for c in COLUMNS) + " |"
    sep = "|---" * (1 + len(EVAL_IOUS) * len(COLUMNS)) + "|"
    keys = [(t, None if c == "total" else c) for t in EVAL_IOUS for c in COLUMNS]
    values = {name: [table.get(t, c) for t, c in keys] for name, table in rows.items()}
    best = [max((v[i] for v in values.values() if v[i] is not None), default=None) for i in range(len(keys))]
    lines = ([f"**{title}**", ""] if title else []) + [head, sep]
    for name, vals in values.items():
        cell = intervals.get(name) if intervals else None
        texts = [_cell(v, cell.interval(*keys[i]) if cell else None) for i, v in enumerate(vals)]
        cells = [f"**{s}**" if v is not None and v == best[i] else s for i, (v, s) in enumerate(zip(vals, texts))]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _signed(d: Difference, iou: float) -> str:
    v, low, high = d.at(iou)
    if v is None or low is None or high is None:
        return "-"
    return f"{v:+.3f} [{low:+.3f}, {high:+.3f}]" + (" *" if d.excludes_zero(iou) else "")


def difference_table(diffs: Sequence[Difference], title: str = "") -> str:
    """Paired differences of total AP (policy minus reference, same resampled episodes); ``*``
    marks an interval that excludes 0."""
    head = "| Difference | " + " | ".join(f"AP@{t:g} total" for t in EVAL_IOUS) + " |"
    lines = ([f"**{title}**", ""] if title else []) + [head, "|---" * (1 + len(EVAL_IOUS)) + "|"]
    lines += [f"| {d.policy} - {d.reference} | " + " | ".join(_signed(d, t) for t in EVAL_IOUS) + " |" for d in diffs]
    return "\n".join(lines)


def routing_accuracy(results: Sequence[EpisodeResult]) -> dict[str, float]:
    """Per policy: share of (agent, frame) routed as the truth says (H_P INTERMEDIATE, X_* LATE)."""
    hits: dict[str, list[bool]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            for a, route in s.routes.items():
                kind = s.kinds.get(a)
                if kind is not None:
                    hits[r.policy].append(route == ("INTERMEDIATE" if kind == "H_P" else "LATE"))
    return {p: float(np.mean(h)) for p, h in hits.items() if h}


def domain_score_table(results: Sequence[EpisodeResult]) -> dict[tuple[float, str, str], dict[str, float]]:
    """(noise, policy, kind) -> mean / max / min / n of S_domain over every (agent, frame) a HyDRA
    policy scored (``hydra`` and ``hydra_heal`` apart: aligned kinds score otherwise)."""
    scores: dict[tuple[float, str, str], list[float]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            for a, v in s.domain_scores.items():
                if a in s.kinds:
                    scores[(r.job.noise, r.policy, s.kinds[a])].append(v)
    return {k: {"mean": float(np.mean(v)), "max": float(np.max(v)), "min": float(np.min(v)), "n": len(v)}
            for k, v in sorted(scores.items())}


def intermediate_shares(results: Sequence[EpisodeResult]) -> dict[tuple[str, str], float]:
    """(policy, true kind) -> share of that kind's agent-frames a scoring (HyDRA) policy routed
    INTERMEDIATE (where the domain classifier's verdict shows)."""
    routed: dict[tuple[str, str], list[bool]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            for a in s.domain_scores:
                if a in s.kinds and a in s.routes:
                    routed[(r.policy, s.kinds[a])].append(s.routes[a] == "INTERMEDIATE")
    return {k: float(np.mean(v)) for k, v in sorted(routed.items())}


def mbit_per_frame(results: Sequence[EpisodeResult]) -> dict[tuple, float]:
    """Mean Mbit the ego received per frame, per (preset, noise, tag, policy), over the episodes played
    under links (every step of every episode weighs the same); empty without links."""
    mbits: dict[tuple, list[float]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            if s.mbit is not None:
                mbits[(r.job.preset, r.job.noise, r.job.tag, r.policy)].append(s.mbit)
    return {k: float(np.mean(v)) for k, v in mbits.items()}


def comm_records(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """``comm.csv``: per cell played under links, mean Mbit per frame beside total AP@0.5 and @0.7
    and their intervals (the points of ``ap_vs_mbit.png``)."""
    records = []
    for key, mbit in sorted(summary["mbit"].items(), key=lambda kv: str(kv[0])):
        row = {"preset": key[0], "noise": key[1], "tag": key[2], "policy": key[3], "mbit_per_frame": mbit}
        for iou in (0.5, 0.7):
            low, high = summary["intervals"][key].interval(iou)
            row.update({f"ap{iou:g}": summary["tables"][key].get(iou), f"ap{iou:g}_low": low, f"ap{iou:g}_high": high})
        records.append(row)
    return records


def summarise(results: Sequence[EpisodeResult], resamples: int = BOOTSTRAP_RESAMPLES,
              seed: int = BOOTSTRAP_SEED) -> dict[str, Any]:
    """Everything the report prints, as plain data: ``tables`` (cell -> APTable, the pooled AP),
    ``intervals`` (cell -> CellAP), ``differences`` ((preset, noise, tag, policy, reference) ->
    Difference), timings, routing, domain scores, iterations and the episodes played."""
    cells = cell_intervals(results, resamples, seed)
    steps_ms: dict[tuple, list[float]] = defaultdict(list)
    iters: dict[tuple, list[int]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            steps_ms[(r.job.preset, r.job.noise, r.job.tag, r.policy)].append(s.step_ms)
            for op, n in s.iterations.items():
                iters[(r.job.noise, r.policy, op)].append(n)
    return {
        "tables": {k: c.table for k, c in cells.items()},
        "intervals": cells,
        "differences": paired_differences(cells),
        "bootstrap": {"unit": "episode", "resamples": resamples, "seed": seed, "level": BOOTSTRAP_LEVEL,
                      "interval": "percentile"},
        "worlds": sorted({r.job.world for r in results}),
        "seeds_per_world": len({r.job.seed for r in results}),
        "data": sorted({tuple(r.job.data) for r in results if r.job.data}),
        "step_ms": {k: float(np.median(v)) for k, v in steps_ms.items()},
        "routing_accuracy": routing_accuracy(results),
        "domain_scores": domain_score_table(results),
        "intermediate_shares": intermediate_shares(results),
        "training_cost": training_costs({r.policy for r in results}),
        "iterations": {k: {"mean": float(np.mean(v)), "max": int(np.max(v)), "n": len(v)} for k, v in iters.items()},
        "mbit": mbit_per_frame(results),
        **_attack_summary(results, cells),
    }


def _attack_summary(results: Sequence[EpisodeResult], cells: Mapping[tuple, CellAP]) -> dict[str, Any]:
    """The attack experiment's detection and recovery tables; nothing for runs without attack jobs."""
    from hydra_env.bench.attack_report import detection_records, recovery_records

    detection = detection_records(results)
    if not detection:
        return {}
    return {"detection": detection, "recovery": recovery_records({"tables": {k: c.table for k, c in cells.items()}})}


def _group_tables(tables: dict[tuple, APTable]) -> dict[tuple, dict[str, APTable]]:
    groups: dict[tuple, dict[str, APTable]] = defaultdict(dict)
    for (preset, noise, tag, policy), t in tables.items():
        groups[(preset, noise, tag)][policy] = t
    return groups


def _header(summary: dict[str, Any]) -> list[str]:
    b, worlds = summary["bootstrap"], summary["worlds"]
    span = f"{worlds[0]}..{worlds[-1]}" if len(worlds) > 1 else f"{worlds[0]}"
    if summary.get("data"):
        where = "; ".join(f"{fmt} dataset {root} (split {split})" for root, fmt, split in summary["data"])
        episodes = f"Episodes per setting: {summary['seeds_per_world']} sequence(s) of the recorded {where}"
    else:
        episodes = (f"Episodes per setting: {len(worlds)} world(s) (dataset seeds {span}) x "
                    f"{summary['seeds_per_world']} sequence(s)")
    return [episodes + "; every policy plays the same episodes.",
            "",
            f"Format: `AP [low, high]`: AP over all frames of the setting (HEAL protocol, global sort) and its "
            f"{b['level']:.0%} {b['interval']} interval from an {b['unit']}-level bootstrap ({b['resamples']} "
            f"resamples of the episodes with replacement, seed {b['seed']}). Bold: best AP of the column. "
            "Differences are paired (both policies on the same resampled episodes); `*`: the interval excludes 0. "
            "With few episodes the percentile interval is rough and tends to be narrow.",
            ""]


def report_markdown(summary: dict[str, Any], command: str = "") -> str:
    """The whole report as Markdown."""
    out = [f"Command: `{command}`", ""] if command else []
    out += _header(summary)
    diffs: dict[tuple, list[Difference]] = defaultdict(list)
    for (preset, noise, tag, _, _), d in summary["differences"].items():
        diffs[(preset, noise, tag)].append(d)
    for (preset, noise, tag), rows in sorted(_group_tables(summary["tables"]).items(), key=lambda kv: str(kv[0])):
        title = f"{preset}{' ' + tag if tag else ''}, pose noise sigma = {noise:g}"
        cells = {p: summary["intervals"][(preset, noise, tag, p)] for p in rows}
        out += [markdown_table(rows, title, cells), ""]
        if diffs[(preset, noise, tag)]:
            out += [difference_table(diffs[(preset, noise, tag)], f"{title}: paired differences"), ""]
    if summary.get("mbit"):
        out += ["**Bytes** (under links: mean Mbit the ego received per frame; `comm.csv`, `ap_vs_mbit.png`)", "",
                "| preset | noise | link | policy | Mbit / frame | AP@0.5 | AP@0.7 |", "|---|---|---|---|---|---|---|"]
        out += [f"| {r['preset']} | {r['noise']:g} | {r['tag']} | {r['policy']} | {r['mbit_per_frame']:.3f} | "
                f"{_cell(r['ap0.5'], (r['ap0.5_low'], r['ap0.5_high']))} | {_cell(r['ap0.7'], (r['ap0.7_low'], r['ap0.7_high']))} |"
                for r in comm_records(summary)] + [""]
    if summary.get("detection"):
        out += ["**Attacker detection** (agent-frames DROPped: TPR of attackers, FPR of honest agents; ROC of "
                "a scored defense's suspicion: AUC, TPR at 3 % FPR; `attack.csv`, `attack_roc.png`)", "",
                "| noise | attack | policy | attacker frames | TPR | honest frames | FPR | AUC | TPR @ 3 % FPR |",
                "|---|---|---|---|---|---|---|---|---|"]
        out += [f"| {r['noise']:g} | {r['attack']} | {r['policy']} | {r['attacker_frames']} | {_cell(r['tpr'])} | "
                f"{r['honest_frames']} | {_cell(r['fpr'])} | {_cell(r['auc'])} | {_cell(r['tpr_at_3'])} |"
                for r in summary["detection"]] + [""]
        if summary.get("recovery"):
            out += ["**AP@0.5 recovered** (of what the attack took from undefended HyDRA; `recovery.csv`)", "",
                    "| preset | noise | attack | policy | AP@0.5 | attack-free | HyDRA lost | recovered |",
                    "|---|---|---|---|---|---|---|---|"]
            out += [f"| {r['preset']} | {r['noise']:g} | {r['attack']} | {r['policy']} | {_cell(r['ap0.5'])} | "
                    f"{_cell(r['ap0.5_attack_free'])} | {_cell(r['reference_lost'])} | {_cell(r['recovered'])} |"
                    for r in summary["recovery"]] + [""]
    if summary["routing_accuracy"]:
        out += ["**Routing accuracy** (H_P -> INTERMEDIATE, X -> LATE, share of agent-frames)", "",
                "| policy | accuracy |", "|---|---|"]
        out += [f"| {p} | {a:.3f} |" for p, a in sorted(summary["routing_accuracy"].items())] + [""]
    if summary["domain_scores"]:
        shares = summary.get("intermediate_shares", {})
        out += ["**Domain scores S_domain** (HyDRA policies, per true kind; routed INTERMEDIATE: share of that "
                "kind's agent-frames)", "", "| noise | policy | kind | mean | max | min | n |", "|---|---|---|---|---|---|---|"]
        out += [f"| {n:g} | {p} | {k} | {v['mean']:.3f} | {v['max']:.3f} | {v['min']:.3f} | {v['n']} |"
                for (n, p, k), v in summary["domain_scores"].items()] + [""]
        if shares:
            out += ["| policy | kind | routed INTERMEDIATE |", "|---|---|---|"]
            out += [f"| {p} | {k} | {v:.3f} |" for (p, k), v in shares.items()] + [""]
    if summary.get("training_cost"):
        out += ["**Training for a new agent kind** (from the zoo's cards; minutes on the 2-core CPU it was trained on)", "",
                "| method | kind | steps | minutes | what it trains |", "|---|---|---|---|---|"]
        out += [f"| {c.method} | {c.kind} | {c.steps} | {c.minutes:.1f} | {c.note} |" for c in summary["training_cost"]]
        out += [""]
    if summary["iterations"]:
        out += ["**Pose-graph iterations**", "", "| noise | policy | operator | mean | max | n |", "|---|---|---|---|---|---|"]
        out += [f"| {n:g} | {p} | {op} | {v['mean']:.1f} | {v['max']} | {v['n']} |"
                for (n, p, op), v in sorted(summary["iterations"].items())] + [""]
    return "\n".join(out)


def ap_records(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One record per (cell, IoU, class): ``ap`` with ``ap_low`` / ``ap_high`` (None when absent)."""
    records = []
    for (preset, noise, tag, policy), cell in summary["intervals"].items():
        for t in EVAL_IOUS:
            for c in COLUMNS:
                cls = None if c == "total" else c
                low, high = cell.interval(t, cls)
                records.append({"preset": preset, "noise": noise, "tag": tag, "policy": policy, "iou": t, "class": c,
                                "ap": cell.table.get(t, cls), "ap_low": low, "ap_high": high})
    return records


def difference_records(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One record per (paired difference, IoU, class): ``diff``, ``low``, ``high``, ``excludes_zero``."""
    records = []
    for (preset, noise, tag, _, _), d in summary["differences"].items():
        for t in EVAL_IOUS:
            for c in COLUMNS:
                cls = None if c == "total" else c
                v, low, high = d.at(t, cls)
                records.append({"preset": preset, "noise": noise, "tag": tag, "policy": d.policy,
                                "reference": d.reference, "iou": t, "class": c, "diff": v, "low": low, "high": high,
                                "excludes_zero": d.excludes_zero(t, cls)})
    return records


def per_world_records(results: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    """Total AP at every IoU of each (preset, noise, tag, policy) in each world, pooled over that
    world's episodes: the per-world spread behind the pooled figures."""
    from hydra_env.bench.runner import accumulate

    tables = accumulate(results, lambda r: (r.job.preset, r.job.noise, r.job.tag, r.policy, r.job.world))
    return [{"preset": k[0], "noise": k[1], "tag": k[2], "policy": k[3], "world": k[4],
             **{f"ap@{iou:g}": t.get(iou) for iou in t.iou_thresholds}} for k, t in sorted(tables.items())]


def _write_csv(path: Path, records: list[dict[str, Any]], fields: Sequence[str]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields))
        w.writeheader()
        w.writerows(records)


def write_outputs(results: Sequence[EpisodeResult], out: Path, command: str = "",
                  resamples: int = BOOTSTRAP_RESAMPLES) -> dict[str, Any]:
    """``results.json``, ``results.csv``, ``differences.csv``, ``report.md`` and the plots into ``out``;
    returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(results, resamples)
    records, diffs, per_world = ap_records(summary), difference_records(summary), per_world_records(results)
    _write_csv(out / "results.csv", records,
               ["preset", "noise", "tag", "policy", "iou", "class", "ap", "ap_low", "ap_high"])
    _write_csv(out / "differences.csv", diffs,
               ["preset", "noise", "tag", "policy", "reference", "iou", "class", "diff", "low", "high",
                "excludes_zero"])
    jobs = {id(r.job): job_record(r.job) for r in results}
    payload = {
        "command": command,
        "worlds": summary["worlds"],
        "seeds_per_world": summary["seeds_per_world"],
        **({"data": [list(d) for d in summary["data"]]} if summary.get("data") else {}),
        "bootstrap": summary["bootstrap"],
        "jobs": list(jobs.values()),
        "ap": records,
        "differences": diffs,
        "per_world": per_world,
        "step_ms_median": [{"preset": k[0], "noise": k[1], "tag": k[2], "policy": k[3], "ms": v}
                           for k, v in summary["step_ms"].items()],
        "routing_accuracy": summary["routing_accuracy"],
        "domain_scores": [{"noise": k[0], "policy": k[1], "kind": k[2], **v} for k, v in summary["domain_scores"].items()],
        "intermediate_shares": [{"policy": k[0], "kind": k[1], "share": v}
                                for k, v in summary["intermediate_shares"].items()],
        "iterations": [{"noise": k[0], "policy": k[1], "operator": k[2], **v} for k, v in summary["iterations"].items()],
        "training_cost": [asdict(c) for c in summary["training_cost"]],
    }
    comm = comm_records(summary)
    if comm:
        payload["comm"] = comm
        _write_csv(out / "comm.csv", comm, list(comm[0]))
    if summary.get("detection"):
        payload["detection"], payload["recovery"] = summary["detection"], summary["recovery"]
        _write_csv(out / "attack.csv", summary["detection"], list(summary["detection"][0]))
        if summary["recovery"]:
            _write_csv(out / "recovery.csv", summary["recovery"], list(summary["recovery"][0]))
    (out / "results.json").write_text(json.dumps(payload, indent=1, default=float))
    (out / "report.md").write_text(report_markdown(summary, command))
    from hydra_env.bench.plots import write_plots

    write_plots(summary, results, out)
    return summary
