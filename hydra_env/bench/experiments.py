"""The paper's experiments as job lists for the runner (``hydra-env bench --experiment NAME``).

* ``main``: the architecture and latent tables, clean and at noise 0.4 (the default run);
* ``noise``: AP vs pose noise (0, 0.2, 0.4, 0.6) on ``latent`` (the paper's noise figure);
* ``ablation``: domain classifier on/off x AG-PGO on/off at noise 0.4 on ``arch``; "classifier off"
  read both ways: every agent LATE (the safe choice without a classifier) and every agent
  INTERMEDIATE (the metadata-blind default a hybrid pipeline falls back to);
* ``scalability``: HyDRA and late fusion with 1..8 H_P collaborators: AP and per-step time;
* ``threshold``: HyDRA over a sweep of ``tau`` (and ``sigma``): AP and routing accuracy;
* ``churn``: every policy on the ``churn`` preset;
* ``fusion``: ego + 1, 2, 3 H_P (``homogeneous``): intermediate vs late fusion of the same
  homogeneous agents, clean and at 0.4 (what makes feature fusion worth choosing);
* ``router``: the learned (PPO) router beside HyDRA and the baselines on ``latent``, ``arch``,
  ``churn`` and ``heldout`` (E_P + H_P + two X_P of sensor domain d2, the kind the shipped router
  never saw in training).

Domain-score statistics and CoAlign vs AG-PGO iteration counts come out of ``main``'s HyDRA runs.

Every experiment plays each setting on ``worlds`` world seeds (dataset seeds ``BENCH_DATA_SEED +
w``) with ``seeds`` episodes (sequences) each: by default 5 worlds x 1 episode, so that each AP
and its bootstrap interval rest on five independently drawn scenes at the cost of about 5 of
today's episodes per setting.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from hydra_env.bench.policies import PolicySpec, parse_policy
from hydra_env.bench.runner import BENCH_DATA_SEED, Job, world_seeds

__all__ = ["EXPERIMENTS", "Experiment", "build_jobs"]

MAIN_POLICIES = ("no_fusion", "late", "intermediate", "metadata", "coalign", "hydra_coalign", "hydra")


@dataclass(frozen=True)
class Experiment:
    """Defaults of one experiment (each overridable from the command line)."""

    name: str
    presets: tuple[str, ...]
    policies: tuple[str, ...]
    noises: tuple[float, ...]
    worlds: int  # world seeds (dataset seeds BENCH_DATA_SEED + w)
    seeds: int  # episodes (sequences) per world
    frames: int
    description: str


THRESHOLD_POLICIES = (tuple(f"hydra(tau={t}, alignment=0)" for t in (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.5))
                      + tuple(f"hydra(sigma={s}, alignment=0)" for s in (0.02, 0.05, 0.2, 0.5)))

EXPERIMENTS: dict[str, Experiment] = {
    "main": Experiment("main", ("arch", "latent"), MAIN_POLICIES, (0.0, 0.4), 5, 1, 20,
                       "architecture and latent tables, clean and sigma 0.4"),
    "noise": Experiment("noise", ("latent",), ("no_fusion", "late", "intermediate", "coalign", "hydra"),
                        (0.0, 0.2, 0.4, 0.6), 5, 1, 20, "AP vs pose noise"),
    "ablation": Experiment("ablation", ("arch",), ("late", "late_agpgo", "intermediate", "intermediate_agpgo",
                                                         "hydra_noalign", "hydra"), (0.4,), 5, 1, 20,
                           "classifier x AG-PGO at sigma 0.4"),
    "scalability": Experiment("scalability", ("scalability",), ("late", "hydra"), (0.0,), 5, 1, 15,
                              "1..8 H_P collaborators: AP and per-step time"),
    "threshold": Experiment("threshold", ("latent", "arch"), THRESHOLD_POLICIES, (0.0,), 5, 1, 15,
                            "HyDRA over tau and sigma: AP and routing accuracy"),
    "churn": Experiment("churn", ("churn",), MAIN_POLICIES, (0.0, 0.4), 5, 1, 30, "agents arriving and leaving"),
    "fusion": Experiment("fusion", ("homogeneous",), ("no_fusion", "late", "intermediate"), (0.0, 0.4), 5, 1, 20,
                         "ego + 1, 2, 3 H_P: intermediate vs late fusion of the same agents"),
    "router": Experiment("router", ("latent", "arch", "churn", "heldout"),
                         ("no_fusion", "late", "intermediate", "coalign", "hydra", "learned"), (0.0, 0.4), 5, 1, 20,
                         "learned router vs HyDRA and baselines, incl. a setting held out of its training"),
}

HELDOUT_KINDS = ("pp-d0-s0", "pp-d2-s2", "pp-d2-s2")
"""The ``heldout`` setting's collaborators: H_P plus two X_P of domain d2 (left out of router training)."""


def build_jobs(presets: Sequence[str], policies: Sequence[str], noises: Sequence[float], seeds: int,
               frames: int, max_collaborators: int = 8, worlds: int = 1, first_world: int = BENCH_DATA_SEED,
               allow_modules: Sequence[str] = ()) -> list[Job]:
    """Jobs of every (preset, noise, world, seed): ``worlds`` world seeds (:func:`world_seeds`,
    ``ValueError`` on a reserved seed) x ``seeds`` sequences each; preset ``scalability`` expands to
    1..max_collaborators H_P agents. ``allow_modules``: modules whose ``module:Class`` policies may
    be imported (:func:`~hydra_env.bench.policies.parse_policy`)."""
    specs: tuple[PolicySpec, ...] = tuple(parse_policy(p, allow_modules) for p in policies)
    jobs = []
    for preset in presets:
        for noise in noises:
            for world in world_seeds(worlds, first_world):
                for seed in range(seeds):
                    jobs.extend(_setting_jobs(preset, float(noise), world, seed, frames, specs, max_collaborators))
    return jobs


def _setting_jobs(preset: str, noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...],
                  max_collaborators: int) -> list[Job]:
    """The job(s) of one episode of one preset: ``scalability`` and ``heldout`` build their own agents."""
    if preset == "scalability":
        return _scalability_jobs(noise, world, seed, frames, specs, max_collaborators)
    if preset == "heldout":
        return [_heldout_job(noise, world, seed, frames, specs)]
    if preset == "homogeneous":
        return _homogeneous_jobs(noise, world, seed, frames, specs)
    return [Job(preset, noise, seed, frames, specs, world=world)]


def _heldout_job(noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...]) -> Job:
    from hydra_env.config import AgentSpec, ChurnConfig, PoseNoise

    churn = ChurnConfig(initial=tuple(AgentSpec(m) for m in HELDOUT_KINDS), leave_out_of_range=False,
                        pose_noise=PoseNoise.sigma(noise))
    return Job("latent", float(noise), seed, frames, specs, overrides=(("churn", churn),), tag="heldout d2",
               world=world)


def _scalability_jobs(noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...],
                      k_max: int) -> list[Job]:
    from hydra_env.config import AgentSpec, ChurnConfig, PoseNoise

    out = []
    for k in range(1, k_max + 1):
        churn = ChurnConfig(initial=(AgentSpec("pp-d0-s0"),) * k, leave_out_of_range=False,
                            pose_noise=PoseNoise.sigma(noise))
        out.append(Job("latent", noise, seed, frames, specs, overrides=(("churn", churn), ("comm_range", 120.0)),
                       tag=f"k={k}", scenario=(("num_cavs", (k_max + 2, k_max + 2)), ("num_rsus", (2, 2))),
                       world=world))
    return out


HOMOGENEOUS_COUNTS = (1, 2, 3)
"""Collaborator counts of the ``homogeneous`` setting (ego + k H_P, the paper's training range)."""


def _homogeneous_jobs(noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...]) -> list[Job]:
    """Ego + k H_P for k in :data:`HOMOGENEOUS_COUNTS` in the bench's ordinary worlds: where
    intermediate fusion of homogeneous agents must beat their late fusion."""
    from hydra_env.config import AgentSpec, ChurnConfig, PoseNoise

    out = []
    for k in HOMOGENEOUS_COUNTS:
        churn = ChurnConfig(initial=(AgentSpec("pp-d0-s0"),) * k, leave_out_of_range=False,
                            pose_noise=PoseNoise.sigma(noise))
        out.append(Job("latent", noise, seed, frames, specs, overrides=(("churn", churn),), tag=f"k={k}", world=world))
    return out
