"""Train the learned router: Stable-Baselines3 PPO on ``hydra_env/CentralRouter-v0`` (``churn``).

    python -m policies.train_router                       # the shipped checkpoint (about 25 min)
    python -m policies.train_router --total-steps 2048 --out /tmp/router --log /tmp/router.csv

Why PPO with ``MultiInputPolicy``: the observation is a ``Dict`` and the action a
``MultiDiscrete`` (route per slot + alignment), both native to SB3's PPO. ``gamma`` defaults to 0:
routes do not change later frames (the reward is each frame's AP), so the problem is a contextual
bandit and discounting future rewards would only add noise. Training runs on a world the
benchmark never plays (dataset seed 0; the bench uses 4242) and, by default, without the
``pp-d2-s2`` kind (sensor domain d2), which the benchmark's ``heldout`` setting then tests.
Logs are CSV (SB3's logger, no tensorboard) plus a tqdm bar; the run stops at ``total_steps`` or
``max_minutes``, whichever comes first.

Under links that cost (issue 29): ``--link-mode real --link-overhead-ms 100 --feature-codecs fp16
int8 sparse sparse@0.1 --comm-cost 0.01`` trains on an env whose routes include the codecs, whose
observations carry each route's size and whose reward is AP less ``comm_cost`` per Mbit received
(the shipped ``router-comm``: docs/results.md). Every ``save_every`` steps the run writes the
checkpoint and an SB3 resume file (``<log>/resume.zip``); ``--resume`` continues from it up to
``total_steps`` in all. ``--policy slot_shared`` trains one network that every slot shares
(:mod:`policies.slot_policy`) instead of SB3's MLP, in which each slot position has weights of its own.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import io
import shlex
import sys
import textwrap
import time
import tokenize
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from tqdm.auto import tqdm

from hydra_env.cli.help import DefaultsHelpFormatter, flag_text, strip_rst
from hydra_env.env.router_features import FEATURE_SETS
from policies.learned_router import DEFAULT_CHECKPOINT, POLICY_KINDS, RouterCard, save_checkpoint

__all__ = ["TrainRouterArgs", "evaluate_router", "main", "make_router_env", "train_router"]


@dataclass
class TrainRouterArgs:
    """Arguments of :func:`train_router` (the defaults reproduce the shipped checkpoint)."""

    preset: str = "churn"  # env preset trained on
    slots: int = 4  # collaborator slots the router controls
    held_out: tuple[str, ...] = ("pp-d2-s2",)  # zoo models left out of the churn mix, never trained on (bare flag: none)
    pose_noises: tuple[float, ...] = (0.0, 0.4)  # sigma of each parallel env (cycled over n_envs)
    presets: tuple[str, ...] = ()  # env presets cycled over n_envs instead of preset (bare flag: preset alone)
    n_envs: int = 2  # parallel envs (one process each when subproc)
    subproc: bool = True  # SubprocVecEnv (uses the cores) instead of DummyVecEnv
    data_seed: int = 0  # world of the training frames (the benchmark plays seed 4242)
    num_sequences: int = 4  # sequences of the training world
    num_frames: int = 50  # frames per sequence (10 Hz)
    smoothing: bool = False  # the ego's smoothing flag (fixed, not learned)
    total_steps: int = 20_480  # env steps over all envs
    max_minutes: float = 28.0  # wall-clock cap of the learning loop
    n_steps: int = 256  # rollout length per env between updates
    batch_size: int = 128  # PPO minibatch size
    n_epochs: int = 8  # PPO epochs over each rollout
    learning_rate: float = 1e-3  # Adam learning rate
    gamma: float = 0.0  # discount factor; 0 as routing is a contextual bandit (why: the module docstring)
    gae_lambda: float = 0.95  # GAE's lambda (bias-variance trade-off of the advantages)
    ent_coef: float = 0.01  # entropy bonus of the PPO loss
    net_arch: tuple[int, ...] = (64, 64)  # hidden layer widths of the policy and value MLPs
    policy: str = "mlp"  # the router's network: "mlp" (SB3's MLP over the flattened observation, every slot position its own weights) or "slot_shared" (one network every slot shares: policies/slot_policy.py)
    seed: int = 0  # seed of PPO and of the envs
    threads: int = 1  # torch threads per env process
    cache_mb: float = 3000.0  # message cache per env (frames repeat across episodes)
    out: str = str(DEFAULT_CHECKPOINT)  # checkpoint path stem (.safetensors + .json)
    log: str | None = None  # CSV folder of SB3's logger (default: <out>-logs)
    progress: bool = True  # tqdm progress bar
    feature_codecs: tuple[str, ...] = ()  # extra INTERMEDIATE routes through these codecs (EnvConfig.feature_codecs)
    link_mode: str = ""  # the link's async_mode, "sim" or "real" ("": no link, free instant messages)
    link_overhead_ms: float = 0.0  # the link's async_overhead_ms
    link_bandwidth_mbps: float = 27.0  # the link's bandwidth_mbps
    receive_budget_bytes: int = 0  # the ego's receive budget per frame in bytes (0: none)
    comm_cost: float = 0.0  # lambda: reward = AP - comm_cost x Mbit received (needs a link)
    vector: str = "hydra"  # "hydra": hydra_env's CentralRouterVectorEnv under SB3 (policies/sb3_vector.py); "sb3": SB3's own SubprocVecEnv / DummyVecEnv (the same transitions, tested)
    message_store: str = ""  # a message store of the training world (hydra-env cache build; "": none, computed)
    features: str = "basic"  # the router's slot columns: "basic" (today's), "relative" (+ view overlap, boxes the ego lacks, matched-centre offset) or "guard" (+ free-space score and AG-PGO pose correction; the env observes ray evidence); RouterObservation
    attacks: tuple[str, ...] = ()  # attack kinds in the arrival mix (hydra_env.config.with_attackers; bare flag: none, every agent honest)
    attack_share: float = 0.25  # share of arrivals that lie, with attacks
    liar_models: tuple[str, ...] = ()  # only these kinds of the mix lie, with attacks (bare flag: every kind)
    attack_map: bool = True  # spoof / remove also attack the map by PGD (Attack.feature_attack); off: box-only lies, far cheaper to train on
    misjudge_cost: float = 0.0  # reward less this per collaborator misjudged (a liar not DROPped, an honest one DROPped): CentralRouterEnv's privileged training signal; 0: AP alone
    init_from: str = ""  # start from this router checkpoint's weights (same slots, net_arch, features and env), not from scratch ("": scratch)
    device: str = "cpu"  # where the envs' models run (EnvConfig.device: cpu, cuda, cuda:N; PPO's small MLP stays on the CPU)
    save_every: int = 2048  # env steps between checkpoint + resume-file writes (0: only at the end)
    resume: bool = False  # continue from <log>/resume.zip (written every save_every steps)


def _env_config(args: TrainRouterArgs, noise: float, preset: str | None = None) -> Any:
    from hydra_env.config import Attack, ChurnConfig, make_config, with_attackers
    from hydra_env.data import DatasetConfig

    preset = args.preset if preset is None else preset
    store = {"message_store": args.message_store} if args.message_store else {}
    if args.features == "guard":
        store["observe_ray_evidence"] = True
    cfg = make_config(preset, noise, cache_mb=args.cache_mb, device=args.device, **store,
                      dataset=DatasetConfig(seed=args.data_seed, num_sequences=args.num_sequences,
                                            num_frames=args.num_frames, domains=("d0", "d1", "d2")),
                      **_comm_overrides(args))
    if args.held_out:
        churn = cfg.churn
        mix = tuple(s for s in churn.mix if s.model not in args.held_out)
        initial = tuple(s for s in churn.initial if s.model not in args.held_out)
        if churn.mix and not mix:
            raise ValueError(f"held_out {args.held_out} removes every kind of the {preset!r} mix")
        cfg = dataclasses.replace(cfg, churn=ChurnConfig(initial=initial, mix=mix, arrival_rate=churn.arrival_rate,
                                                         mean_lifetime=churn.mean_lifetime,
                                                         leave_out_of_range=churn.leave_out_of_range,
                                                         pose_noise=churn.pose_noise))
    if args.attacks:
        attacks = tuple(Attack(k, feature_attack=args.attack_map) for k in args.attacks)
        cfg = dataclasses.replace(cfg, churn=with_attackers(cfg.churn, attacks, args.attack_share,
                                                            tuple(args.liar_models) or None))
    elif args.liar_models:
        raise ValueError("liar_models needs attacks (--attacks KIND ...)")
    return cfg


def _comm_overrides(args: TrainRouterArgs) -> dict[str, Any]:
    """The EnvConfig fields of the link, codec routes and price (none without ``link_mode``)."""
    from hydra_env.comm.link import LinkConfig

    if not args.link_mode:
        if args.comm_cost or args.receive_budget_bytes:
            raise ValueError("comm_cost and receive_budget_bytes need a link (--link-mode sim|real)")
        return {"feature_codecs": tuple(args.feature_codecs)} if args.feature_codecs else {}
    link = LinkConfig(bandwidth_mbps=args.link_bandwidth_mbps, async_mode=args.link_mode,
                      async_overhead_ms=args.link_overhead_ms,
                      receive_budget_bytes=args.receive_budget_bytes or None)
    return {"link": link, "feature_codecs": tuple(args.feature_codecs), "observe_route_bytes": True,
            "comm_cost": args.comm_cost}


def training_env_signature(args: TrainRouterArgs) -> dict[str, Any]:
    """The card's ``env`` of a router trained with ``args`` (routes, codecs, link, price)."""
    from policies.learned_router import env_signature

    return env_signature(_env_config(args, args.pose_noises[0]))


def make_router_env(args: TrainRouterArgs, rank: int) -> Callable[[], Any]:
    """Factory of the ``rank``-th training env (a Monitor-wrapped CentralRouterEnv)."""

    def build() -> Any:
        import torch
        from stable_baselines3.common.monitor import Monitor

        from hydra_env.env.central import CentralRouterEnv

        torch.set_num_threads(args.threads)
        noise = args.pose_noises[rank % len(args.pose_noises)]
        preset = args.presets[rank % len(args.presets)] if args.presets else args.preset
        env = CentralRouterEnv(slots=args.slots, smoothing=args.smoothing, config=_env_config(args, noise, preset),
                               features=args.features, misjudge_cost=args.misjudge_cost)
        return Monitor(env)

    return build


class _Progress(BaseCallback):
    """SB3 callback: tqdm bar with the recent mean reward; saves every ``save_every`` steps
    (``save(model)``); stops at the wall-clock cap."""

    def __init__(self, total: int, max_minutes: float, enabled: bool, save_every: int = 0,
                 save: Callable[[Any], None] | None = None) -> None:
        super().__init__()
        self.total, self.max_minutes, self.enabled = total, max_minutes, enabled
        self.save_every, self.save = save_every, save

    def _on_training_start(self) -> None:
        self.bar = tqdm(total=self.total, initial=self.model.num_timesteps, desc="router PPO", unit="step",
                        disable=not self.enabled)
        self.t0 = time.time()
        self.rewards: list[float] = []
        self.saved_at = self.model.num_timesteps

    def _on_step(self) -> bool:
        self.bar.update(self.training_env.num_envs)
        self.rewards.extend(float(r) for r in self.locals["rewards"])
        if len(self.rewards) >= 256:
            self.bar.set_postfix(reward=f"{np.mean(self.rewards[-256:]):.3f}")
            self.rewards = self.rewards[-256:]
        if self.save is not None and self.save_every and self.num_timesteps - self.saved_at >= self.save_every:
            self.save(self.model)
            self.saved_at = self.num_timesteps
        return time.time() - self.t0 < 60.0 * self.max_minutes

    def _on_training_end(self) -> None:
        self.bar.close()


def _training_vec_env(args: TrainRouterArgs) -> Any:
    """The SB3 vector env of ``args.n_envs`` training envs: hydra_env's vector env (subprocesses when
    ``subproc``) under :class:`policies.sb3_vector.SB3VectorEnv` and ``VecMonitor``, or SB3's own."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    if args.vector == "sb3":
        factories = [make_router_env(args, i) for i in range(args.n_envs)]
        return SubprocVecEnv(factories, start_method="spawn") if args.subproc and args.n_envs > 1 else DummyVecEnv(factories)
    if args.vector != "hydra":
        raise ValueError(f"vector must be 'hydra' or 'sb3'; got {args.vector!r}")
    from hydra_env.env.vector import CentralRouterVectorEnv
    from policies.sb3_vector import SB3VectorEnv

    per_env = []
    for rank in range(args.n_envs):
        noise = args.pose_noises[rank % len(args.pose_noises)]
        preset = args.presets[rank % len(args.presets)] if args.presets else args.preset
        per_env.append({"slots": args.slots, "smoothing": args.smoothing, "config": _env_config(args, noise, preset),
                        "features": args.features, "misjudge_cost": args.misjudge_cost})
    mode = "async" if args.subproc and args.n_envs > 1 else "sync"
    inner = CentralRouterVectorEnv(args.n_envs, mode=mode, autoreset_mode="SameStep", env_kwargs=per_env,
                                   threads=args.threads)
    return VecMonitor(SB3VectorEnv(inner))


def initial_weights(policy: Any, args: TrainRouterArgs) -> None:
    """Load ``args.init_from``'s weights into ``policy`` (a fine-tuning start); a checkpoint of
    other slots, layers or features is a ``ValueError`` naming what differs, one of another env a
    ``RouterEnvMismatch`` (the check a router's play makes)."""
    from policies.learned_router import _check_env, load_checkpoint

    loaded, card = load_checkpoint(args.init_from)
    diffs = [f"{name} {theirs!r} (this run: {ours!r})" for name, theirs, ours in (
        ("slots", card.slots, args.slots), ("net_arch", card.net_arch, tuple(args.net_arch)),
        ("policy", card.policy, args.policy), ("features", card.features, args.features)) if theirs != ours]
    if diffs:
        raise ValueError(f"init_from {args.init_from} does not fit this run: {'; '.join(diffs)}")
    _check_env(card, _env_config(args, args.pose_noises[0]), args.init_from)  # routes, codecs, link: as when played
    policy.load_state_dict(loaded.state_dict(), strict=True)


def resume_path(args: TrainRouterArgs) -> Path:
    """The SB3 resume file of a run (``<log>/resume.zip``)."""
    return Path(args.log if args.log is not None else f"{args.out}-logs") / "resume.zip"


def train_router(args: TrainRouterArgs, save: Callable[[Any, dict[str, Any]], None] | None = None
                 ) -> tuple[Any, dict[str, Any]]:
    """Train with PPO (from the resume file with ``args.resume``); ``save(model, summary)`` every
    ``save_every`` steps; returns the SB3 model and a summary (steps, minutes, final mean reward)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import configure

    from policies.learned_router import policy_class

    policy = policy_class(args.policy)  # an unknown network is refused before any env starts
    torch.set_num_threads(args.threads)
    vec = _training_vec_env(args)
    vec.seed(args.seed)
    log_dir = args.log if args.log is not None else f"{args.out}-logs"
    resume = resume_path(args)
    if args.resume and resume.exists():
        model = PPO.load(resume, env=vec, device="cpu")
    else:
        model = PPO(policy, vec, n_steps=args.n_steps, batch_size=args.batch_size, n_epochs=args.n_epochs,
                    learning_rate=args.learning_rate, gamma=args.gamma, gae_lambda=args.gae_lambda,
                    ent_coef=args.ent_coef, seed=args.seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": list(args.net_arch), "activation_fn": torch.nn.Tanh})
        if args.init_from:
            initial_weights(model.policy, args)
    t0, start = time.time(), int(model.num_timesteps)
    model.set_logger(configure(log_dir if not start else str(Path(log_dir) / f"resumed-{start}"), ["csv"]))

    def summary_of(m: Any) -> dict[str, Any]:
        recent = [ep["r"] / max(ep["l"], 1) for ep in m.ep_info_buffer]
        return {"steps": int(m.num_timesteps), "minutes": round((time.time() - t0) / 60.0, 2),
                "resumed_from_step": start,
                "mean_step_reward_last_episodes": round(float(np.mean(recent)), 4) if recent else None,
                "log_dir": _portable(log_dir)}

    def checkpoint(m: Any) -> None:
        resume.parent.mkdir(parents=True, exist_ok=True)
        m.save(resume)
        if save is not None:
            save(m, summary_of(m))

    progress = _Progress(args.total_steps, args.max_minutes, args.progress, args.save_every, checkpoint)
    model.learn(total_timesteps=max(args.total_steps - start, 0), callback=progress, reset_num_timesteps=not args.resume)
    checkpoint(model)
    summary = summary_of(model)
    vec.close()
    return model, summary


def _portable(path: str) -> str:
    """``path`` relative to the working directory when it lies below it (cards are committed)."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def evaluate_router(choose: Callable[[dict[str, np.ndarray]], np.ndarray], env: Any, episodes: int,
                    seed: int) -> float:
    """Mean per-step reward of ``choose(obs) -> action`` over ``episodes`` episodes of ``env``
    (a CentralRouterEnv), reset with seeds ``seed, seed + 1, ...``."""
    rewards = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed + e)
        done = False
        while not done:
            obs, r, terminated, truncated, _ = env.step(choose(obs))
            rewards.append(r)
            done = terminated or truncated
    return float(np.mean(rewards))


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, DefaultsHelpFormatter):
    """Defaults shown after every flag; the description (the module docstring) keeps its lines."""


def _field_docs(cls: type) -> dict[str, str]:
    """Each dataclass field's documentation, read from ``cls``'s source: the string literal after the
    field (an attribute docstring) or else its trailing comment; {} when the source is unavailable."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    comments = {t.start[0]: t.string.lstrip("#").strip()
                for t in tokenize.generate_tokens(io.StringIO(source).readline) if t.type == tokenize.COMMENT}
    body = ast.parse(source).body[0].body
    docs = {}
    for node, after in zip(body, [*body[1:], None]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            text = _docstring(after) or next(
                (comments[n] for n in range(node.lineno, node.end_lineno + 1) if n in comments), "")
            if text:
                docs[node.target.id] = text
    return docs


def _docstring(node: ast.stmt | None) -> str:
    """The text of ``node`` if it is a bare string literal (an attribute docstring), else ''."""
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
        return " ".join(inspect.cleandoc(node.value.value).split())
    return ""


def _field_help(name: str, default: Any, docs: dict[str, str]) -> str:
    """A flag's help: its field's documentation without RST markup, plus tuple defaults spelt as typed
    (argparse would print the tuple's repr); other defaults are added by the formatter."""
    text = strip_rst(docs.get(name, f"TrainRouterArgs.{name}")).replace("%", "%%")
    if isinstance(default, tuple):
        text += f" (default: {flag_text(default, ' ') if default else 'none'})"
    return text


def _parser() -> argparse.ArgumentParser:
    """The flags of ``python -m policies.train_router``: one per TrainRouterArgs field, with its
    default and, as help, the field's documentation."""
    p = argparse.ArgumentParser(prog="python -m policies.train_router", description=strip_rst(__doc__),
                                formatter_class=_HelpFormatter)
    docs = _field_docs(TrainRouterArgs)
    for f in dataclasses.fields(TrainRouterArgs):
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        help_ = _field_help(f.name, default, docs)
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_)
        elif isinstance(default, tuple):
            kind = type(default[0]) if default else str
            p.add_argument(flag, type=kind, nargs="*", default=default, help=help_)
        elif f.name == "log":
            p.add_argument(flag, default=default, help=help_)
        elif f.name == "vector":
            p.add_argument(flag, choices=("hydra", "sb3"), default=default, help=help_)
        elif f.name == "features":
            p.add_argument(flag, choices=tuple(FEATURE_SETS), default=default, help=help_)
        elif f.name == "policy":
            p.add_argument(flag, choices=POLICY_KINDS, default=default, help=help_)
        else:
            p.add_argument(flag, type=type(default), default=default, help=help_)
    return p


def parse_args(argv: Sequence[str]) -> TrainRouterArgs:
    """``argv`` parsed into :class:`TrainRouterArgs` (lists back to the dataclass's tuples)."""
    ns = _parser().parse_args(list(argv))
    return TrainRouterArgs(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in vars(ns).items()})


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the flags, train, save the checkpoint and its card; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    command = "python -m policies.train_router" + ("" if not argv else " " + shlex.join(argv))
    fields = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(args).items()}
    env = training_env_signature(args)

    def save(model: Any, summary: dict[str, Any]) -> tuple[Path, Path]:
        card = RouterCard.new(args.slots, tuple(args.net_arch), args.smoothing, {"command": command, **fields},
                              summary, env, args.features, args.policy)
        return save_checkpoint(model.policy, card, args.out)

    model, summary = train_router(args, save)
    weights, meta = save(model, summary)
    print(f"router: {summary['steps']} steps in {summary['minutes']:.1f} min, recent mean step reward "
          f"{summary['mean_step_reward_last_episodes']}; saved {weights} ({weights.stat().st_size / 1024:.0f} kB) "
          f"and {meta}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
