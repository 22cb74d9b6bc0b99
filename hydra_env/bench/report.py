"""Benchmark outputs: paper-format tables (Markdown, best in bold), JSON/CSV records and plots."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env import CLASS_NAMES
from hydra_env.bench.runner import EpisodeResult, accumulate, job_record
from hydra_env.metrics import APTable

__all__ = ["domain_score_table", "markdown_table", "routing_accuracy", "summarise", "write_outputs"]

IOUS = (0.3, 0.5, 0.7)
COLUMNS = (*CLASS_NAMES, "total")


def _cell(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f}"


def markdown_table(rows: dict[str, APTable], title: str = "") -> str:
    """Rows = policies; columns = AP@0.3/0.5/0.7 x classes + total; best of each column in bold."""
    head = "| Method | " + " | ".join(f"AP@{t:g} {c}" for t in IOUS for c in COLUMNS) + " |"
    sep = "|---" * (1 + len(IOUS) * len(COLUMNS)) + "|"
    values = {name: [table.get(t, None if c == "total" else c) for t in IOUS for c in COLUMNS]
              for name, table in rows.items()}
    best = [max((v[i] for v in values.values() if v[i] is not None), default=None) for i in range(len(IOUS) * len(COLUMNS))]
    lines = ([f"**{title}**", ""] if title else []) + [head, sep]
    for name, vals in values.items():
        cells = [f"**{_cell(v)}**" if v is not None and v == best[i] else _cell(v) for i, v in enumerate(vals)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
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


def domain_score_table(results: Sequence[EpisodeResult]) -> dict[tuple[float, str], dict[str, float]]:
    """(noise, kind) -> mean / max / min / n of S_domain over every (agent, frame) a HyDRA policy scored."""
    scores: dict[tuple[float, str], list[float]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            for a, v in s.domain_scores.items():
                if a in s.kinds:
                    scores[(r.job.noise, s.kinds[a])].append(v)
    return {k: {"mean": float(np.mean(v)), "max": float(np.max(v)), "min": float(np.min(v)), "n": len(v)}
            for k, v in sorted(scores.items())}


def summarise(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Everything the report prints, as plain data."""
    tables = accumulate(results, lambda r: (r.job.preset, r.job.noise, r.job.tag, r.policy))
    steps_ms: dict[tuple, list[float]] = defaultdict(list)
    iters: dict[tuple, list[int]] = defaultdict(list)
    for r in results:
        for s in r.steps:
            steps_ms[(r.job.preset, r.job.noise, r.job.tag, r.policy)].append(s.step_ms)
            for op, n in s.iterations.items():
                iters[(r.job.noise, r.policy, op)].append(n)
    return {
        "tables": tables,
        "step_ms": {k: float(np.median(v)) for k, v in steps_ms.items()},
        "routing_accuracy": routing_accuracy(results),
        "domain_scores": domain_score_table(results),
        "iterations": {k: {"mean": float(np.mean(v)), "max": int(np.max(v)), "n": len(v)} for k, v in iters.items()},
    }


def _group_tables(tables: dict[tuple, APTable]) -> dict[tuple, dict[str, APTable]]:
    groups: dict[tuple, dict[str, APTable]] = defaultdict(dict)
    for (preset, noise, tag, policy), t in tables.items():
        groups[(preset, noise, tag)][policy] = t
    return groups


def report_markdown(summary: dict[str, Any], command: str = "") -> str:
    """The whole report as Markdown."""
    out = [f"Command: `{command}`", ""] if command else []
    for (preset, noise, tag), rows in sorted(_group_tables(summary["tables"]).items(), key=lambda kv: str(kv[0])):
        title = f"{preset}{' ' + tag if tag else ''}, pose noise sigma = {noise:g}"
        out += [markdown_table(rows, title), ""]
    if summary["routing_accuracy"]:
        out += ["**Routing accuracy** (H_P -> INTERMEDIATE, X -> LATE, share of agent-frames)", "",
                "| policy | accuracy |", "|---|---|"]
        out += [f"| {p} | {a:.3f} |" for p, a in sorted(summary["routing_accuracy"].items())] + [""]
    if summary["domain_scores"]:
        out += ["**Domain scores S_domain** (HyDRA, per true kind)", "", "| noise | kind | mean | max | min | n |",
                "|---|---|---|---|---|---|"]
        out += [f"| {n:g} | {k} | {v['mean']:.3f} | {v['max']:.3f} | {v['min']:.3f} | {v['n']} |"
                for (n, k), v in summary["domain_scores"].items()] + [""]
    if summary["iterations"]:
        out += ["**Pose-graph iterations**", "", "| noise | policy | operator | mean | max | n |", "|---|---|---|---|---|---|"]
        out += [f"| {n:g} | {p} | {op} | {v['mean']:.1f} | {v['max']} | {v['n']} |"
                for (n, p, op), v in sorted(summary["iterations"].items())] + [""]
    return "\n".join(out)


def write_outputs(results: Sequence[EpisodeResult], out: Path, command: str = "") -> dict[str, Any]:
    """``results.json``, ``results.csv``, ``report.md`` and the plots into ``out``; returns the summary."""
    out.mkdir(parents=True, exist_ok=True)
    summary = summarise(results)
    records = []
    for (preset, noise, tag, policy), table in summary["tables"].items():
        for t in IOUS:
            for c in COLUMNS:
                records.append({"preset": preset, "noise": noise, "tag": tag, "policy": policy, "iou": t, "class": c,
                                "ap": table.get(t, None if c == "total" else c)})
    with (out / "results.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["preset", "noise", "tag", "policy", "iou", "class", "ap"])
        w.writeheader()
        w.writerows(records)
    jobs = {id(r.job): job_record(r.job) for r in results}
    payload = {
        "command": command,
        "jobs": list(jobs.values()),
        "ap": records,
        "step_ms_median": [{"preset": k[0], "noise": k[1], "tag": k[2], "policy": k[3], "ms": v}
                           for k, v in summary["step_ms"].items()],
        "routing_accuracy": summary["routing_accuracy"],
        "domain_scores": [{"noise": k[0], "kind": k[1], **v} for k, v in summary["domain_scores"].items()],
        "iterations": [{"noise": k[0], "policy": k[1], "operator": k[2], **v} for k, v in summary["iterations"].items()],
    }
    (out / "results.json").write_text(json.dumps(payload, indent=1, default=float))
    (out / "report.md").write_text(report_markdown(summary, command))
    from hydra_env.bench.plots import write_plots

    write_plots(summary, results, out)
    return summary
