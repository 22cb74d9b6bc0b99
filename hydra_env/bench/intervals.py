"""Spread of the benchmark's APs: episode-level bootstrap intervals and paired policy differences.

The unit of the bootstrap is the *episode* (one (world, seed) job): frames of one episode share a
scene and are far from independent, episodes are not. Each cell's AP (a setting x policy) is the
dataset-level AP over all its frames (HEAL protocol, global sort), exactly as before; its interval
is the 95% percentile interval of that same AP recomputed on resamples of the episodes with
replacement (:func:`hydra_env.metrics.bootstrap_ap`). Policies of one setting play the very same
episodes, so one set of resamples serves them all and the interval of a *difference* between two
policies comes from the same resampled episodes (paired): it is much narrower than the two
intervals side by side suggest.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from hydra_env.bench.runner import EpisodeResult
from hydra_env.metrics import (APTable, DetectionAccumulator, EpisodeMatches, bootstrap_ap, bootstrap_counts,
                               percentile_interval, pool_matches)

__all__ = ["BOOTSTRAP_LEVEL", "BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "CellAP", "Difference", "cell_intervals",
           "difference_pairs", "episode_matches", "paired_differences"]

BOOTSTRAP_RESAMPLES = 1000
"""Default resamples of the episodes (``--bootstrap``)."""
BOOTSTRAP_SEED = 20240
"""Seed of the resamples: fixed, so the same results always give the same intervals."""
BOOTSTRAP_LEVEL = 0.95
"""Coverage of the percentile intervals."""

Cell = tuple[str, float, str, str]
"""(preset, noise, tag, policy): one row of one table."""


def _value(a: NDArray[np.float64], t: int, c: int) -> float | None:
    v = float(a[t, c])
    return None if np.isnan(v) else v


def _column(table: APTable, iou: float, cls: str | None) -> tuple[int, int]:
    t = [round(x, 9) for x in table.iou_thresholds].index(round(float(iou), 9))
    c = len(table.classes) if cls in (None, "total") else table.classes.index(cls)
    return t, c


@dataclass(frozen=True)
class CellAP:
    """One cell's AP table, its bootstrap resamples and its interval.

    ``samples`` is ``(R, T, C + 1)``, ``low`` / ``high`` are ``(T, C + 1)`` (last column: total;
    NaN where the class is absent); ``episodes`` lists the (world, seed) of the pooled episodes.
    """

    table: APTable
    samples: NDArray[np.float64]
    low: NDArray[np.float64]
    high: NDArray[np.float64]
    episodes: tuple[tuple[int, int], ...]

    def interval(self, iou: float, cls: str | None = None) -> tuple[float | None, float | None]:
        """(low, high) of ``cls`` (``None`` / ``"total"``: the total) at ``iou``; ``None`` when absent."""
        t, c = _column(self.table, iou, cls)
        return _value(self.low, t, c), _value(self.high, t, c)


@dataclass(frozen=True)
class Difference:
    """AP of ``policy`` minus AP of ``reference`` on the same episodes, with its paired interval.

    Arrays are ``(T, C + 1)`` (last column: total), NaN where a class is absent.
    """

    policy: str
    reference: str
    iou_thresholds: tuple[float, ...]
    classes: tuple[str, ...]
    diff: NDArray[np.float64]
    low: NDArray[np.float64]
    high: NDArray[np.float64]

    def at(self, iou: float, cls: str | None = None) -> tuple[float | None, float | None, float | None]:
        """(difference, low, high) of ``cls`` (``None``: total) at ``iou``."""
        t = [round(x, 9) for x in self.iou_thresholds].index(round(float(iou), 9))
        c = len(self.classes) if cls in (None, "total") else self.classes.index(cls)
        return _value(self.diff, t, c), _value(self.low, t, c), _value(self.high, t, c)

    def excludes_zero(self, iou: float, cls: str | None = None) -> bool:
        """True when the whole interval lies on one side of 0 (the ordering holds over resamples)."""
        _, low, high = self.at(iou, cls)
        return low is not None and high is not None and (low > 0.0 or high < 0.0)


def episode_matches(result: EpisodeResult) -> EpisodeMatches:
    """Every step of one policy's episode matched once (HEAL protocol, the env's default IoU)."""
    acc = DetectionAccumulator()
    for s in result.steps:
        acc.add_frame(s.final[0], s.final[1], s.final[2], s.gt[0], s.gt[1])
    return acc.matches()


def _table_array(table: APTable) -> NDArray[np.float64]:
    cols = [[np.nan if v is None else v for v in row] for row in table.ap] + [
        [np.nan if v is None else v for v in table.total]]
    return np.array(cols, dtype=np.float64).T  # (T, C + 1)


def cell_intervals(results: Sequence[EpisodeResult], resamples: int = BOOTSTRAP_RESAMPLES,
                   seed: int = BOOTSTRAP_SEED, level: float = BOOTSTRAP_LEVEL) -> dict[Cell, CellAP]:
    """Every (preset, noise, tag, policy) cell: pooled AP (in result order, as
    :func:`hydra_env.bench.runner.accumulate`) and its episode-bootstrap interval.

    The policies of one setting (preset, noise, tag) get the same resamples; raises ``ValueError``
    when they did not play the same episodes (pairing would be meaningless).
    """
    grouped: dict[Cell, list[EpisodeResult]] = {}
    for r in results:
        grouped.setdefault((r.job.preset, r.job.noise, r.job.tag, r.policy), []).append(r)
    settings: dict[tuple[str, float, str], tuple[tuple[int, int], ...]] = {}
    out: dict[Cell, CellAP] = {}
    for cell, episodes in grouped.items():
        keys = tuple((r.job.world, r.job.seed) for r in episodes)
        expected = settings.setdefault(cell[:3], keys)
        if keys != expected:
            raise ValueError(f"policy {cell[3]!r} in {cell[:3]} played episodes {keys}, the setting's first policy "
                             f"played {expected}: paired intervals need the same episodes in the same order")
        matches = [episode_matches(r) for r in episodes]
        samples = bootstrap_ap(matches, bootstrap_counts(len(matches), resamples, seed))
        low, high = percentile_interval(samples, level)
        out[cell] = CellAP(pool_matches(matches).table(), samples, low, high, keys)
    return out


def difference_pairs(policies: Sequence[str], reference: str = "late") -> list[tuple[str, str]]:
    """(policy, reference) pairs worth a paired difference: every policy minus ``reference``
    (when present), and every HyDRA variant (name starting with ``hydra``) minus every other
    non-HyDRA policy."""
    pairs = [(p, reference) for p in policies if reference in policies and p != reference]
    hydras = [p for p in policies if p.startswith("hydra")]
    pairs += [(h, b) for h in hydras for b in policies if not b.startswith("hydra") and b != reference]
    return list(dict.fromkeys(pairs))


def paired_differences(cells: dict[Cell, CellAP], level: float = BOOTSTRAP_LEVEL,
                       reference: str = "late") -> dict[tuple[str, float, str, str, str], Difference]:
    """Per setting, the :func:`difference_pairs` of its policies: (preset, noise, tag, policy,
    reference) -> :class:`Difference` (same resampled episodes for both policies)."""
    by_setting: dict[tuple[str, float, str], list[str]] = {}
    for cell in cells:
        by_setting.setdefault(cell[:3], []).append(cell[3])
    out: dict[tuple[str, float, str, str, str], Difference] = {}
    for setting, policies in by_setting.items():
        for p, ref in difference_pairs(policies, reference):
            a, b = cells[(*setting, p)], cells[(*setting, ref)]
            samples = a.samples - b.samples
            low, high = percentile_interval(samples, level)
            out[(*setting, p, ref)] = Difference(p, ref, a.table.iou_thresholds, a.table.classes,
                                                 _table_array(a.table) - _table_array(b.table), low, high)
    return out
