"""Nothing the env hands out aliases what it keeps (issue 13, item 2).

Every array returned by ``reset`` / ``step`` (observations, infos, nested), by the wrappers and by
``render`` is modified in place, every returned dict and list is modified too, and the env must then
behave exactly as an untouched twin: same rewards, observations and infos on later steps and after
a reset to the same seed (when the message cache serves the same frames again). ``env.last``
(the last step's boxes and poses) is read-only. Also here: what is returned is the same in another
process (same seed, same thread count).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import hydra_env
from conftest import digest, run_in_fresh_processes
from hydra_env.data import DatasetConfig
from hydra_env.env.central import CentralRouterEnv
from hydra_env.env.public import public_infos
from hydra_env.env.wrappers import FixedSlots

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=4, domains=("d0", "d1", "d2"))
CHURNY = DatasetConfig(seed=3, num_sequences=1, num_frames=8, domains=("d0", "d1", "d2"))


def scribble(tree: Any) -> None:
    """Modify ``tree`` in place everywhere it can be: arrays overwritten, dicts and lists grown."""
    if isinstance(tree, np.ndarray):
        assert tree.flags.writeable, "returned arrays are writeable copies"
        tree[...] = (tree * 0.5 + 7).astype(tree.dtype) if tree.dtype != bool else ~tree
    elif isinstance(tree, dict):
        for value in list(tree.values()):
            scribble(value)
        for key in [k for k, v in tree.items() if not isinstance(v, (np.ndarray, dict, list, tuple))]:
            tree[key] = "scribbled"  # scalars can only be replaced
        tree["__scribbled__"] = np.ones(3)
    elif isinstance(tree, list):
        for value in tree:
            scribble(value)
        tree.append("scribbled")
    elif isinstance(tree, tuple):
        for value in tree:
            scribble(value)


def actions_for(obs: dict[str, Any], agents: list[str], step: int) -> dict[str, Any]:
    """Deterministic actions that use every allowed route and every alignment over a few steps
    (``obs`` is the twin's, untouched: its action masks are intact)."""
    def route(i: int, a: str) -> int:
        allowed = np.flatnonzero(obs[a]["action_mask"])
        return int(allowed[(i + step) % len(allowed)])

    return {a: np.array([step % 3, step % 2]) if a == "ego" else route(i, a) for i, a in enumerate(agents)}


def play_twins(make: Any, seed: int, steps: int, reset_again: bool = True) -> int:
    """Play ``make()`` and an untouched twin in lockstep, scribbling on everything ``make()``'s env
    returns; the number of departures (terminations) seen."""
    departures = 0
    env, twin = make(), make()
    out, ref = env.reset(seed=seed), twin.reset(seed=seed)
    for episode in range(2 if reset_again else 1):
        if episode:
            out, ref = env.reset(seed=seed), twin.reset(seed=seed)
        assert digest(*out) == digest(*ref)
        scribble(list(out))
        for t in range(steps):
            if not env.agents:
                break
            acts = actions_for(ref[0], env.agents, t)
            out, ref = env.step(acts), twin.step(acts)
            assert digest(*out) == digest(*ref), f"episode {episode} step {t}"
            departures += sum(bool(v) for v in ref[2].values())
            scribble(list(out))
    return departures


def test_features_observation_is_a_copy_not_the_cache() -> None:
    """The reported case: halving ``obs[a]["features"]`` in place changed the reward and the features
    the same frame had after the next reset."""
    make = lambda: hydra_env.parallel_env("latent", dataset=TINY, max_boxes=16, observe_features=True)  # noqa: E731
    env, twin = make(), make()
    obs, _ = env.reset(seed=0)
    twin.reset(seed=0)
    first = obs["cav_000"]["features"].copy()
    for a in env.agents[1:]:
        obs[a]["features"] *= 0.5
    acts = {"ego": np.array([0, 0]), **{a: 2 for a in env.agents[1:]}}  # INTERMEDIATE: fuses the feature maps
    assert env.step(acts)[1] == twin.step(acts)[1]
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["cav_000"]["features"], first)


def test_every_returned_array_and_dict_of_the_env_is_a_copy() -> None:
    play_twins(lambda: hydra_env.parallel_env("latent", pose_noise=0.2, dataset=TINY, max_boxes=16,
                                              observe_features=True), seed=1, steps=TINY.num_frames)


def test_departed_and_final_observations_are_copies_too() -> None:
    """Departing agents and the truncating step hand out the last observation again: a copy."""
    departures = play_twins(lambda: hydra_env.parallel_env("churn", pose_noise=0.2, dataset=CHURNY, max_boxes=8,
                                                           max_agents=32), seed=2, steps=CHURNY.num_frames,
                            reset_again=False)
    assert departures > 0, "the episode must include a departure"


def test_env_last_is_read_only() -> None:
    env = hydra_env.parallel_env("latent", dataset=TINY, max_boxes=16)
    env.reset(seed=0)
    env.step({"ego": np.array([0, 0]), **{a: 0 for a in env.agents[1:]}})  # stage 1 = the ego's cached message
    last = env.last
    arrays = [last.stage1.boxes, last.stage1.scores, last.stage1.labels, last.final.boxes, last.final.scores,
              last.final.labels, last.gt.boxes, last.gt.labels, last.gt.ids, *last.reported.values(),
              *last.true.values(), *last.used.values()]
    for arr in arrays:
        with pytest.raises(ValueError, match="read-only"):
            arr[...] = 0


def test_collaborators_are_copies_that_cannot_change_the_play() -> None:
    """Issue 28 (9): ``env.collaborators`` handed out the live objects; setting one's model or domain,
    or drawing from its pose-noise generator, changed what the env played."""
    env, twin = (hydra_env.parallel_env("latent", pose_noise=0.4, dataset=TINY) for _ in range(2))
    env.reset(seed=2), twin.reset(seed=2)
    for c in env.collaborators.values():
        c.model, c.domain = "voxelnet-d0-s4", "d2"
        c.noise_state.sample()  # advances the copy's generator, not the env's
    with pytest.raises(TypeError):
        env.collaborators["cav_000"] = None  # the mapping itself is read-only
    assert {a: (c.model, c.domain) for a, c in env.collaborators.items()} == \
           {a: (c.model, c.domain) for a, c in twin.collaborators.items()}
    acts = {a: np.array([2, 0]) if a == "ego" else 1 for a in env.agents}
    assert digest(*env.step(acts)) == digest(*twin.step(acts))


def test_fixed_slots_returns_copies() -> None:
    play_twins(lambda: FixedSlots(hydra_env.parallel_env("churn", pose_noise=0.2, dataset=TINY, max_boxes=8,
                                                         observe_features=True), 2), seed=3, steps=TINY.num_frames)


def test_central_router_returns_copies() -> None:
    """Including the truncating step, which used to hand back the previous step's observation object."""
    env, twin = (CentralRouterEnv(preset="latent", slots=3, dataset=TINY) for _ in range(2))
    for seed in (0, 0):
        obs, info = env.reset(seed=seed)
        ref, ref_info = twin.reset(seed=seed)
        assert digest(obs, info) == digest(ref, ref_info)
        scribble(obs)
        done = False
        while not done:
            action = np.array([2, 1, 0, 2])
            obs, r, term, trunc, info = env.step(action)
            ref, r_ref, _, _, ref_info = twin.step(action)
            assert digest(obs, r, info) == digest(ref, r_ref, ref_info)
            scribble(obs)
            scribble(info)
            done = term or trunc


def test_public_infos_do_not_alias_the_callers_infos() -> None:
    env = hydra_env.parallel_env("latent", dataset=TINY)
    env.reset(seed=0)
    *_, infos = env.step({"ego": np.array([0, 0]), **{a: 1 for a in env.agents[1:]}})
    before = digest(infos)
    scribble(public_infos(infos))
    assert digest(infos) == before


def test_render_returns_a_fresh_image() -> None:
    env = hydra_env.parallel_env("latent", dataset=TINY, render_mode="rgb_array")
    env.reset(seed=0)
    env.step({"ego": np.array([0, 0]), **{a: 1 for a in env.agents[1:]}})
    image = env.render()
    first = image.copy()
    image[...] = 0
    np.testing.assert_array_equal(env.render(), first)


EPISODE_DIGEST = """
import numpy as np, torch
from conftest import digest
torch.set_num_threads(1)  # the thread count is part of the determinism contract (near-tied boxes)
import hydra_env
from hydra_env.data import DatasetConfig
world = DatasetConfig(seed=3, num_sequences=1, num_frames=3, domains=("d0", "d1", "d2"))
env = hydra_env.parallel_env("latent", pose_noise=0.4, dataset=world, max_boxes=16, observe_features=True)
outputs = [env.reset(seed=7)]
for t, ego in enumerate(([2, 1], [1, 0], [0, 1])):
    outputs.append(env.step({"ego": np.array(ego), "cav_000": 2, "cav_001": 1, "cav_002": (t + 1) % 3}))
print(digest(*outputs))
"""


def test_rewards_and_observations_are_identical_across_processes() -> None:
    """Two fresh interpreters (other hash salts), one thread each: the same episode, byte for byte
    (rewards, observations with feature maps, infos)."""
    first, second = run_in_fresh_processes([(EPISODE_DIGEST, "0"), (EPISODE_DIGEST, "4242")])  # side by side
    assert len(first) == 64
    assert second == first
