"""The attack experiment's own tables (issue 31): attacker detection per agent-frame and AP recovered.

Jobs of the ``attack`` preset are tagged ``attack=KIND`` (``attack=none``: the same episode, every
agent honest). Per (noise, attack, policy):

* **Detection.** An attacker agent-frame counts as detected when the policy DROPs it; ``tpr`` is the
  share of the attacker's agent-frames DROPped, ``fpr`` (``honest_dropped``) the share of honest
  agent-frames DROPped in the same jobs. A defense that scores agents (``explain()["suspicion"]``,
  kept as ``StepRecord.suspicion``) also gets its ROC: ``auc`` and ``tpr_at_3`` (TPR at 3 % FPR, the
  operating point CAD reports 91.5 % at). Its negatives are the honest agent-frames of those jobs
  *and* every agent-frame of their attack-free twins (same noise and policy): the attacker is the
  same kind of agent in every episode, so without the twins a score that merely tells that agent
  apart from the others (its honest Soft-AP, its distance) would pass for detecting the lie.
* **Recovery.** ``lost`` = undefended AP@0.5 attack-free minus under attack (``reference``: HyDRA, the
  routing every defense builds on), ``recovered`` = (the policy's AP under attack minus the
  reference's) / ``lost``: 1.0 gets back everything the attack took.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from hydra_env.bench.runner import EpisodeResult

__all__ = ["ATTACK_REFERENCE", "FPR_POINT", "attack_of", "detection_records", "recovery_records", "roc",
           "roc_curves"]

ATTACK_REFERENCE = "hydra"
"""The undefended policy the recovery is measured from (every defense is HyDRA's routing plus DROPs)."""

FPR_POINT = 0.03
"""The false-positive rate ``tpr_at_3`` is read at (CAD: 91.5 % of attacks caught at 3 % FPR)."""


def attack_of(tag: str) -> str | None:
    """The attack of a job tag (``"attack=spoof"`` -> ``"spoof"``), None for a job of another preset."""
    for part in tag.split():
        if part.startswith("attack="):
            return part.removeprefix("attack=")
    return None


def roc(positives: Sequence[float], negatives: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(fpr, tpr)`` of the rule "suspicion > t" over every threshold t (from above all to below all)."""
    pos, neg = np.asarray(positives, dtype=np.float64), np.asarray(negatives, dtype=np.float64)
    thresholds = np.unique(np.concatenate([pos, neg]))[::-1]
    fpr = np.array([0.0, *[(neg >= t).mean() if len(neg) else 0.0 for t in thresholds]])
    tpr = np.array([0.0, *[(pos >= t).mean() if len(pos) else 0.0 for t in thresholds]])
    return fpr, tpr


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """Probability that an attacker's suspicion exceeds an honest agent's (ties count half)."""
    greater = (pos[:, None] > neg[None, :]).mean()
    ties = (pos[:, None] == neg[None, :]).mean()
    return float(greater + 0.5 * ties)


def _tpr_at(pos: np.ndarray, neg: np.ndarray, fpr: float) -> float:
    """Largest TPR of "suspicion >= t" whose FPR stays <= ``fpr``."""
    f, t = roc(pos, neg)
    return float(t[f <= fpr + 1e-12].max())


def _suspicions(results: Sequence[EpisodeResult]) -> dict[tuple, tuple[list[float], list[float]]]:
    """``(noise, attack, policy) -> (attacker scores, honest scores)`` of the scored policies: the
    honest ones of the attacked jobs plus every one of the attack-free twins (module docstring)."""
    scores: dict[tuple, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
    free: dict[tuple, list[float]] = defaultdict(list)
    for r in results:
        attack = attack_of(r.job.tag)
        if attack is None:
            continue
        for s in r.steps:
            for a, v in s.suspicion.items():
                if attack == "none":
                    free[(r.job.noise, r.policy)].append(float(v))
                else:
                    scores[(r.job.noise, attack, r.policy)][0 if a in s.attacks else 1].append(float(v))
    return {k: (pos, [*neg, *free[(k[0], k[2])]]) for k, (pos, neg) in scores.items()}


def detection_records(results: Sequence[EpisodeResult]) -> list[dict[str, Any]]:
    """Per (noise, attack, policy) of the attack jobs: agent-frames, TPR and FPR of the DROPs, and
    where the policy scores suspicion, AUC and TPR at :data:`FPR_POINT` (module docstring)."""
    drops: dict[tuple, list[list[bool]]] = defaultdict(lambda: [[], []])  # [attacker, honest]
    for r in results:
        attack = attack_of(r.job.tag)
        if attack is None:
            continue
        key = (r.job.noise, attack, r.policy)
        for s in r.steps:
            for a, route in s.routes.items():
                drops[key][0 if a in s.attacks else 1].append(route == "DROP")
    scores = _suspicions(results)
    out = []
    for key in sorted(drops, key=str):
        (att, hon), (ps, ns) = drops[key], scores.get(key, ([], []))
        row = {"noise": key[0], "attack": key[1], "policy": key[2], "attacker_frames": len(att),
               "tpr": float(np.mean(att)) if att else None, "honest_frames": len(hon),
               "fpr": float(np.mean(hon)) if hon else None, "auc": None, "tpr_at_3": None}
        if ps and ns:
            pos, neg = np.asarray(ps, dtype=np.float64), np.asarray(ns, dtype=np.float64)
            row.update(auc=_auc(pos, neg), tpr_at_3=_tpr_at(pos, neg, FPR_POINT))
        out.append(row)
    return out


def recovery_records(summary: dict[str, Any]) -> list[dict[str, Any]]:
    """Per (preset, noise, attack, policy) of the attack jobs: AP@0.5 under attack, attack-free, the
    AP the reference lost and the share of it the policy recovered (None where nothing was lost)."""
    ap = {}
    for (preset, noise, tag, policy), table in summary["tables"].items():
        attack = attack_of(tag)
        if attack is not None:
            ap[(preset, noise, attack, policy)] = table.get(0.5)
    out = []
    for (preset, noise, attack, policy), value in sorted(ap.items(), key=lambda kv: str(kv[0])):
        if attack == "none":
            continue
        free = ap.get((preset, noise, "none", policy))
        ref_attacked = ap.get((preset, noise, attack, ATTACK_REFERENCE))
        ref_free = ap.get((preset, noise, "none", ATTACK_REFERENCE))
        lost = None if ref_attacked is None or ref_free is None else ref_free - ref_attacked
        recovered = None if lost is None or lost <= 0 or value is None else (value - ref_attacked) / lost
        out.append({"preset": preset, "noise": noise, "attack": attack, "policy": policy, "ap0.5": value,
                    "ap0.5_attack_free": free, "reference_lost": lost, "recovered": recovered})
    return out


def roc_curves(results: Sequence[EpisodeResult]) -> dict[tuple, tuple[np.ndarray, np.ndarray]]:
    """``(noise, attack, policy) -> (fpr, tpr)`` for every scored policy of the attack jobs (negatives
    as :func:`detection_records`'s)."""
    return {k: roc(p, n) for k, (p, n) in _suspicions(results).items() if p and n}
