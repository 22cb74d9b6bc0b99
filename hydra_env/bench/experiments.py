"""The paper's experiments as job lists for the runner (``hydra-env bench --experiment NAME``).

Each experiment is a sweep file shipped in ``hydra_env/bench/sweeps/`` (:mod:`hydra_env.bench.sweep`):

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
  never saw in training);
* ``comm``: AP against Mbit received under links that cost (issue 29);
* ``attack``: one lying collaborator among three (``attack`` preset), each attack beside its
  attack-free twin, undefended fusion against the defenses: detection, ROC and AP recovered.

Domain-score statistics and CoAlign vs AG-PGO iteration counts come out of ``main``'s HyDRA runs.

Every experiment plays each setting on ``worlds`` world seeds (dataset seeds ``BENCH_DATA_SEED +
w``) with ``seeds`` episodes (sequences) each: by default 5 worlds x 1 episode, so that each AP
and its bootstrap interval rest on five independently drawn scenes at the cost of about 5 of
today's episodes per setting.
"""

from __future__ import annotations

from collections.abc import Sequence
from importlib.resources import files
from pathlib import Path

from hydra_env.bench.jobs import BENCH_DATA_SEED, Job, world_seeds
from hydra_env.bench.policy_strings import PolicySpec, parse_policies
from hydra_env.bench.sweep import (ATTACK_SETTINGS, COLLABORATOR_PRESETS, FUSION_DEFAULT, HOMOGENEOUS_COUNTS, ChurnSetting,
                                    LinkSetting, Sweep, check_grid, load_sweep)

__all__ = ["EXPERIMENTS", "Experiment", "SWEEPS_DIR", "build_jobs", "sweep_jobs"]

Experiment = Sweep
"""An experiment is a sweep (:class:`hydra_env.bench.sweep.Sweep`); the name stays for callers."""

SWEEPS_DIR = Path(str(files("hydra_env.bench") / "sweeps"))
"""The shipped sweep files, one per built-in experiment (``hydra-env bench --sweep`` takes a copy)."""

EXPERIMENT_NAMES = ("main", "noise", "ablation", "scalability", "threshold", "churn", "fusion", "router", "comm",
                    "attack")
"""The built-in experiments in the order ``--help`` lists them: ``SWEEPS_DIR/<name>.toml`` each."""

EXPERIMENTS: dict[str, Sweep] = {name: load_sweep(SWEEPS_DIR / f"{name}.toml") for name in EXPERIMENT_NAMES}

MAIN_POLICIES = EXPERIMENTS["main"].policies
THRESHOLD_POLICIES = EXPERIMENTS["threshold"].policies

HELDOUT_KINDS = ("pp-d0-s0", "pp-d2-s2", "pp-d2-s2")
"""The ``heldout`` setting's collaborators: H_P plus two X_P of domain d2 (left out of router training)."""


def sweep_jobs(sweep: Sweep, allow_modules: Sequence[str] = ()) -> list[Job]:
    """The jobs of ``sweep``; ``module:Class`` policies may come from the modules its caller allowed
    (``sweep.allow_modules``, set by ``load_sweep(path, allow_modules=...)``, never by the file) and
    from ``allow_modules``."""
    return build_jobs(sweep.presets, sweep.policies, sweep.noises, sweep.seeds, sweep.frames,
                      max_collaborators=sweep.max_collaborators, worlds=sweep.worlds, first_world=sweep.first_world,
                      allow_modules=(*sweep.allow_modules, *allow_modules), churn=sweep.churn, links=sweep.links,
                      fusion=sweep.fusion, collaborators=sweep.collaborators)


def build_jobs(presets: Sequence[str], policies: Sequence[str], noises: Sequence[float], seeds: int,
               frames: int | Sequence[int], max_collaborators: int = 8, worlds: int = 1,
               first_world: int = BENCH_DATA_SEED, allow_modules: Sequence[str] = (),
               churn: Sequence[ChurnSetting] = (), links: Sequence[LinkSetting] = (), fusion: Sequence[str] = (),
               collaborators: Sequence[str] = ()) -> list[Job]:
    """Jobs of every (preset, noise, world, seed, frames): ``worlds`` world seeds (:func:`world_seeds`,
    ``ValueError`` on a reserved seed) x ``seeds`` sequences each; preset ``scalability`` expands to
    1..max_collaborators H_P agents, preset ``churn`` to one job per ``churn`` setting (tag
    ``churn=NAME``) when given. Several ``frames`` values tag each job ``frames=N``; each of
    ``links`` repeats every job under its link (tag ``link=NAME``, :meth:`LinkSetting.overrides`).
    ``collaborators`` replaces the ``arch`` / ``latent`` episodes' collaborators (tag ``kinds=...``);
    each of ``fusion`` repeats every job with that stage-1 fusion operator (tag ``fusion=NAME``,
    ``EnvConfig.fusion_operator``; :data:`~hydra_env.bench.sweep.FUSION_DEFAULT` the ego model's own).
    ``allow_modules``: modules whose ``module:Class`` policies and ``module:factory`` plug-ins may be
    imported (:func:`~hydra_env.bench.policy_strings.parse_policy`; a job naming a plug-in gets them as
    ``EnvConfig.allow_modules``). Before anything is built, the grid's
    sizes are checked against their bounds (:func:`~hydra_env.bench.sweep.check_grid`) and the
    policies parsed, each name once (:func:`~hydra_env.bench.policy_strings.parse_policies`);
    ``ValueError`` naming the field otherwise."""
    lengths = tuple(frames) if isinstance(frames, Sequence) else (frames,)
    check_grid(presets, policies, noises, worlds, seeds, lengths, max_collaborators, first_world, churn, links, fusion,
               collaborators)
    specs: tuple[PolicySpec, ...] = parse_policies(policies, allow_modules)
    jobs = []
    for preset in presets:
        for noise in noises:
            for world in world_seeds(worlds, first_world):
                for seed in range(seeds):
                    for n in lengths:
                        setting = _setting_jobs(preset, float(noise), world, seed, n, specs, max_collaborators, churn)
                        setting = [_tagged(j, f"frames={n}") if len(lengths) > 1 else j for j in setting]
                        if collaborators:
                            setting = [_with_collaborators(j, collaborators) for j in setting]
                        if fusion:
                            setting = [_fused(j, f) for j in setting for f in fusion]
                        jobs.extend(_linked(setting, links) if links else setting)
    return [_allowed(j, tuple(allow_modules)) for j in jobs] if allow_modules else jobs


def _with_collaborators(job: Job, kinds: Sequence[str]) -> Job:
    """An ``arch`` / ``latent`` episode's job with ``kinds`` as its collaborators (joining in that order,
    at the job's pose noise), tagged ``kinds=...``; any other job as it is."""
    from dataclasses import replace

    from hydra_env.config import AgentSpec, ChurnConfig, EnvConfig, PoseNoise

    if job.preset not in COLLABORATOR_PRESETS or any(k == "churn" for k, _ in job.overrides):
        return job  # heldout, homogeneous and scalability set their own agents
    churn = ChurnConfig(initial=tuple(AgentSpec(m) for m in kinds), leave_out_of_range=False,
                        pose_noise=PoseNoise.sigma(job.noise))
    overrides = (*job.overrides, ("churn", churn))
    if len(kinds) > EnvConfig.max_agents:  # each initial agent takes a fresh id of the pool
        overrides += (("max_agents", len(kinds)),)
    return _tagged(replace(job, overrides=overrides), f"kinds={','.join(kinds)}")


def _fused(job: Job, operator: str) -> Job:
    """``job`` with the ego's stage-1 fusion ``operator`` (:data:`FUSION_DEFAULT`: its own), tagged."""
    from dataclasses import replace

    chosen = None if operator == FUSION_DEFAULT else operator
    return _tagged(replace(job, overrides=(*job.overrides, ("fusion_operator", chosen))), f"fusion={operator}")


def _allowed(job: Job, allow_modules: tuple[str, ...]) -> Job:
    """``job`` with ``EnvConfig.allow_modules`` set when it names a plug-in (fusion operator or detector),
    so that its ``module:factory`` plug-ins load; a job naming none stays as it was (its results' key too)."""
    from dataclasses import replace

    from hydra_env.core.plugins import is_plugin_model

    values = dict(job.overrides)
    churn = values.get("churn")
    kinds = () if churn is None else (*churn.initial, *churn.mix)
    if values.get("fusion_operator") is None and not any(is_plugin_model(s.model) for s in kinds):
        return job
    return replace(job, overrides=(*job.overrides, ("allow_modules", allow_modules)))


def _linked(jobs: Sequence[Job], links: Sequence[LinkSetting]) -> list[Job]:
    """Every job once per link setting: its overrides plus the link's, tagged ``link=NAME``."""
    from dataclasses import replace

    return [_tagged(replace(j, overrides=(*j.overrides, *link.overrides())), f"link={link.name}")
            for j in jobs for link in links]


def _tagged(job: Job, extra: str) -> Job:
    """``job`` with ``extra`` appended to its tag (the tables' grouping of a grid axis)."""
    from dataclasses import replace

    return replace(job, tag=f"{job.tag} {extra}".strip())


def _setting_jobs(preset: str, noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...],
                  max_collaborators: int, churn: Sequence[ChurnSetting] = ()) -> list[Job]:
    """The job(s) of one episode of one preset: ``scalability``, ``heldout`` and ``homogeneous`` build
    their own agents, ``churn`` one job per churn setting."""
    if preset == "scalability":
        return _scalability_jobs(noise, world, seed, frames, specs, max_collaborators)
    if preset == "heldout":
        return [_heldout_job(noise, world, seed, frames, specs)]
    if preset == "homogeneous":
        return _homogeneous_jobs(noise, world, seed, frames, specs)
    if preset == "attack":
        return _attack_jobs(noise, world, seed, frames, specs)
    if preset == "churn" and churn:
        return [Job(preset, noise, seed, frames, specs, overrides=(("churn", c.config(noise)),), tag=f"churn={c.name}",
                    world=world) for c in churn]
    return [Job(preset, noise, seed, frames, specs, world=world)]


def _attack_jobs(noise: float, world: int, seed: int, frames: int, specs: tuple[PolicySpec, ...]) -> list[Job]:
    """One job per :data:`ATTACK_SETTINGS` on the same episode (``attack_churn``: the H_P lies), tagged
    ``attack=KIND``; ``attack=none`` is its attack-free twin (same agents, join order and draws)."""
    from dataclasses import replace

    from hydra_env.config import attack_churn

    out = []
    for kind in ATTACK_SETTINGS:
        churn = attack_churn("spoof" if kind == "none" else kind, noise)
        if kind == "none":
            churn = replace(churn, initial=tuple(replace(s, attack=None) for s in churn.initial))
        out.append(Job("attack", float(noise), seed, frames, specs, overrides=(("churn", churn),), tag=f"attack={kind}",
                       world=world))
    return out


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
