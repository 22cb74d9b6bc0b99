"""Benchmark plots (matplotlib, Agg): AP vs noise, scalability, domain scores, threshold sweep, BEV examples.

Every AP is drawn with error bars: its episode-bootstrap interval (``summary["intervals"]``).
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hydra_env.bench.runner import EpisodeResult

__all__ = ["write_plots"]


def _figure(ncols: int = 1, width: float = 5.0, height: float = 4.0):  # noqa: ANN202
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]


def _ap_and_err(summary: dict[str, Any], key: tuple, iou: float) -> tuple[float, float, float]:
    """(AP, distance down to the interval's low, distance up to its high) of total AP at ``iou``;
    an absent AP plots as 0 without a bar."""
    ap = summary["tables"][key].get(iou)
    low, high = summary["intervals"][key].interval(iou)
    if ap is None or low is None or high is None:
        return ap or 0.0, 0.0, 0.0
    return ap, max(ap - low, 0.0), max(high - ap, 0.0)


def _errorbar(ax, xs: Sequence[float], points: Sequence[tuple[float, float, float]], **kw: Any) -> None:  # noqa: ANN001
    ys, down, up = (list(v) for v in zip(*points)) if points else ([], [], [])
    ax.errorbar(xs, ys, yerr=[down, up], capsize=3, **kw)


def write_plots(summary: dict[str, Any], results: Sequence[EpisodeResult], out: Path) -> list[Path]:
    """Every plot the results support; returns the files written."""
    written = []
    for fn in (_noise_plot, _scalability_plot, _domain_plot, _threshold_plot, _comm_plot, _attack_roc_plot, _bev_examples):
        path = fn(summary, results, out)
        if path is not None:
            written.append(path)
    return written


def _panel_grid(n: int, max_cols: int, panel_inches: tuple[float, float]) -> tuple[Any, list[Any]]:
    """A figure of ``n`` panels, at most ``max_cols`` a row, each ``panel_inches`` (w, h), and its axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = min(n, max_cols)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(panel_inches[0] * cols, panel_inches[1] * rows), dpi=100)
    FigureCanvasAgg(fig)
    return fig, [fig.add_subplot(rows, cols, i + 1) for i in range(n)]


def _comm_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001, ARG001
    """AP@0.5 against mean Mbit per frame (log scale), one panel per (preset, noise, link), a point
    per policy with its interval: the bytes-vs-AP trade-off of ``--experiment comm``."""
    mbit = summary.get("mbit", {})
    if not mbit:
        return None
    panels = sorted({k[:3] for k in mbit}, key=str)
    fig, axes = _panel_grid(len(panels), 4, (4.2, 3.6))
    policies = sorted({k[3] for k in mbit})
    for i, (panel, ax) in enumerate(zip(panels, axes)):
        for n, policy in enumerate(policies):
            key = (*panel, policy)
            if key in mbit:
                _errorbar(ax, [max(mbit[key], 1e-4)], [_ap_and_err(summary, key, 0.5)], marker="o", ls="none",
                          color=f"C{n % 10}", label=policy)
        ax.set_xscale("log")
        ax.set_xlabel("Mbit received per frame")
        ax.set_ylabel("total AP@0.5")
        ax.set_title(f"{panel[0]} sigma={panel[1]:g} {panel[2]}", fontsize=9)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "ap_vs_mbit.png"
    fig.savefig(path)
    return path


def _attack_roc_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001, ARG001
    """One ROC panel per (noise, attack), a curve per scored defense (suspicion), the 3 % FPR marked."""
    from hydra_env.bench.attack_report import FPR_POINT, roc_curves

    curves = roc_curves(results)
    if not curves:
        return None
    panels = sorted({k[:2] for k in curves}, key=str)
    fig, axes = _panel_grid(len(panels), 5, (3.4, 3.2))
    policies = sorted({k[2] for k in curves})
    for i, (panel, ax) in enumerate(zip(panels, axes)):
        for n, policy in enumerate(policies):
            if (*panel, policy) in curves:
                fpr, tpr = curves[(*panel, policy)]
                ax.step(fpr, tpr, where="post", color=f"C{n % 10}", label=policy)
        ax.axvline(FPR_POINT, color="grey", lw=0.8, ls=":")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.5)
        ax.set_xlabel("FPR (honest agent-frames)")
        ax.set_ylabel("TPR (attacker agent-frames)")
        ax.set_title(f"{panel[1]}, sigma={panel[0]:g}", fontsize=9)
        if i == 0:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "attack_roc.png"
    fig.savefig(path)
    return path


def _noise_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001
    by = defaultdict(dict)
    for key in summary["tables"]:
        preset, noise, tag, policy = key
        if not tag:
            by[(preset, policy)][noise] = key
    presets = sorted({p for p, _ in by if len(by[(p, _)]) > 1})
    if not presets:
        return None
    fig, axes = _figure(2 * len(presets))
    for i, preset in enumerate(presets):
        for j, iou in enumerate((0.5, 0.7)):
            ax = axes[2 * i + j]
            rows = [(policy, series) for (p, policy), series in sorted(by.items()) if p == preset]
            for n, (policy, series) in enumerate(rows):
                xs = sorted(series)
                dodge = 0.006 * (n - (len(rows) - 1) / 2)  # side by side, so the bars stay readable
                _errorbar(ax, [x + dodge for x in xs], [_ap_and_err(summary, series[x], iou) for x in xs],
                          marker="o", label=policy)
            ax.set_xlabel("pose noise sigma (m, deg)")
            ax.set_ylabel(f"total AP@{iou:g}")
            ax.set_title(f"{preset}: AP@{iou:g} vs pose noise (95% bootstrap intervals)", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path = out / "ap_vs_noise.png"
    fig.savefig(path)
    return path


def _scalability_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001
    ap, ms = defaultdict(dict), defaultdict(dict)
    mean_k = defaultdict(list)  # collaborators actually present (fewer than asked when the world lacks agents)
    for r in results:
        if re.fullmatch(r"k=\d+", r.job.tag or ""):
            mean_k[(r.job.tag, r.policy)].extend(s.collaborators for s in r.steps)
    for key in summary["tables"]:
        preset, noise, tag, policy = key
        if re.fullmatch(r"k=\d+", tag or ""):
            k = float(np.mean(mean_k[(tag, policy)]))
            ap[policy][k] = _ap_and_err(summary, key, 0.5)
            ms[policy][k] = summary["step_ms"][key]
    if not ap:
        return None
    fig, (a1, a2) = _figure(2)
    for policy in sorted(ap):
        ks = sorted(ap[policy])
        _errorbar(a1, ks, [ap[policy][k] for k in ks], marker="o", label=policy)
        a2.plot(ks, [ms[policy][k] for k in ks], marker="o", label=policy)
    a1.set_xlabel("H_P collaborators (mean present)")
    a1.set_ylabel("total AP@0.5")
    a2.set_xlabel("H_P collaborators (mean present)")
    a2.set_ylabel("median step time [ms]")
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    path = out / "scalability.png"
    fig.savefig(path)
    return path


def _domain_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001
    scores = defaultdict(list)
    for r in results:
        for s in r.steps:
            for a, v in s.domain_scores.items():
                if a in s.kinds:
                    scores[(s.kinds[a], r.job.noise, r.policy)].append(v)
    if not scores:
        return None
    keys = sorted(scores)
    several = len({p for _, _, p in keys}) > 1  # e.g. hydra and hydra_heal: label each box with its policy
    fig, (ax,) = _figure(1, width=max(6.0, 0.45 * len(keys)), height=4.0 + (1.2 if several else 0.0))
    ax.boxplot([scores[k] for k in keys], showfliers=True)
    ax.set_xticks(range(1, len(keys) + 1),  # works on matplotlib 3.7+
                  [f"{k}, sigma {n:g}" + (f", {p}" if several else "") for k, n, p in keys],
                  rotation=90 if several else 0, fontsize=8)
    ax.set_ylabel("S_domain (Soft-AP)")
    ax.set_title("domain scores per agent kind")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    path = out / "domain_scores.png"
    fig.savefig(path)
    return path


def _threshold_plot(summary, results, out: Path) -> Path | None:  # noqa: ANN001
    pattern = re.compile(r"hydra\((tau|sigma)=([0-9.]+)")
    acc = summary["routing_accuracy"]
    series = defaultdict(dict)
    for key in summary["tables"]:
        preset, noise, tag, policy = key
        m = pattern.match(policy)
        if m:
            series[(m.group(1), preset)][float(m.group(2))] = (_ap_and_err(summary, key, 0.5), acc.get(policy, np.nan))
    if not series:
        return None
    params = sorted({p for p, _ in series})
    fig, axes = _figure(len(params))
    for ax, param in zip(axes, params):
        for (p, preset), s in sorted(series.items()):
            if p != param:
                continue
            xs = sorted(s)
            _errorbar(ax, xs, [s[x][0] for x in xs], marker="o", label=f"{preset} AP@0.5")
        xs_all = sorted({x for (p, _), s in series.items() if p == param for x in s})
        accs = [np.nanmean([s[x][1] for (p, _), s in series.items() if p == param and x in s]) for x in xs_all]
        ax.plot(xs_all, accs, "k--", marker="s", label="routing accuracy")
        ax.set_xlabel(param)
        ax.set_title(f"HyDRA vs {param}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "threshold_sweep.png"
    fig.savefig(path)
    return path


def _bev_examples(summary, results, out: Path) -> Path | None:  # noqa: ANN001
    from hydra_env.data.render import box_patches

    first = [r for r in results if r.job == results[0].job] if results else []
    if not first or not first[0].steps:
        return None
    t = len(first[0].steps) // 2
    fig, axes = _figure(len(first), width=3.6, height=3.8)
    for ax, r in zip(axes, first):
        s = r.steps[t]
        box_patches(ax, s.gt[0].astype(np.float64), "#2ca02c", fill=False, z=3, lw=1.2)
        box_patches(ax, s.final[0].astype(np.float64), "#d62728", fill=False, z=4, lw=0.8)
        ax.plot([0], [0], marker="*", color="black", markersize=10)
        ax.set_xlim(-48, 48)
        ax.set_ylim(-48, 48)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{r.policy}\nAP@0.5 {s.reward:.2f}", fontsize=8)
    fig.suptitle(f"{results[0].job.preset}, sigma {results[0].job.noise:g}, frame {t}: GT green, final red", fontsize=9)
    fig.tight_layout()
    path = out / "bev_examples.png"
    fig.savefig(path)
    return path
