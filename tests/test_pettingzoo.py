"""PettingZoo's conventions: the ``hydra_v0`` module (AEC and parallel), its API, seed and state
tests, numpy action masks and the global state."""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import api_test, parallel_seed_test, state_test
from pettingzoo.utils import BaseWrapper, wrappers

from conftest import run_in_fresh_process

import hydra_env
from hydra_env import hydra_v0
from hydra_env.data import DatasetConfig
from hydra_env.env.parallel_env import HydraParallelEnv
from hydra_env.env.router_features import SLOT_FEATURES
from hydra_env.env.spaces import EgoActionSpace, split_ego_mask
from hydra_env.env.state import EGO_STATE_FEATURES
from hydra_env.env.wrappers import FixedSlots, fixed_slots_name

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=4, domains=("d0", "d1", "d2"))
"""One short sequence: every test here stays within a few seconds."""


def _par(preset: str = "churn", **kw: Any) -> HydraParallelEnv:
    return hydra_v0.parallel_env(preset=preset, pose_noise=0.2, dataset=TINY, **kw)


def test_the_module_gives_aec_raw_and_parallel_envs() -> None:
    aec, raw, par = hydra_v0.env(dataset=TINY), hydra_v0.raw_env(dataset=TINY), _par("latent")
    assert isinstance(aec, wrappers.OrderEnforcingWrapper) and not isinstance(raw, BaseWrapper)
    assert isinstance(aec.unwrapped, HydraParallelEnv) and isinstance(raw.unwrapped, HydraParallelEnv)
    assert isinstance(par, HydraParallelEnv) and type(par) is type(hydra_env.parallel_env("latent", dataset=TINY))
    assert aec.metadata["name"] == par.metadata["name"] == "hydra_v0"
    assert hydra_env.hydra_v0 is hydra_v0 and "hydra_v0" in dir(hydra_env)
    with pytest.raises(ValueError, match="preset"):
        hydra_v0.env(preset="nope")


def test_importing_the_module_imports_no_torch() -> None:
    code = "import json, sys; from hydra_env import hydra_v0; print(json.dumps('torch' in sys.modules))"
    assert json.loads(run_in_fresh_process(code, "0")) is False


def test_aec_api_test_passes_with_no_action_mask_warning() -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Action mask")  # e.g. "Action mask is not a NumPy array"
        api_test(hydra_v0.env(preset="churn", pose_noise=0.2, dataset=TINY), num_cycles=10)


def _recording(make: Callable[[], Any], acted: set[str]) -> Callable[[], Any]:
    """``make`` whose envs note every agent that is given an action."""
    def build() -> Any:
        env = make()
        step = env.step

        def recorded(actions: dict) -> Any:
            acted.update(actions)
            return step(actions)
        env.step = recorded
        return env
    return build


@pytest.mark.parametrize("preset", ["latent", "arch", "churn"])
def test_parallel_seed_test_passes(preset: str) -> None:
    acted: set[str] = set()
    parallel_seed_test(_recording(lambda: _par(preset), acted), num_cycles=10)
    first = _par(preset)
    first.reset(seed=42)
    if preset == "churn":  # the test stepped agents that arrived after the reset: their spaces were seeded too
        assert acted - set(first.agents)


def test_parallel_seed_test_passes_on_fixed_slots() -> None:
    # every slot held (latent: 3 collaborators): the test samples without masks, and an empty slot
    # refuses anything but DROP; churn under FixedSlots is covered by the masked test below
    parallel_seed_test(lambda: FixedSlots(_par("latent"), 3), num_cycles=10)


def _masked_run(make: Callable[[], Any], seed: int, episodes: int = 2) -> list[Any]:
    """Everything two episodes return, actions sampled from the spaces under the observations' masks."""
    env = make()
    out: list[Any] = []
    for e in range(episodes):
        obs, infos = env.reset(seed=seed if e == 0 else None)
        out.append((obs, infos))
        while env.agents:
            actions = {a: env.action_space(a).sample(mask=obs[a]["action_mask"]) for a in env.agents}
            obs, *rest = env.step(actions)
            out.append((actions, obs, *rest, env.state()))
    return out


@pytest.mark.parametrize("wrap", [False, True], ids=["churn", "fixed_slots_churn"])
def test_churn_runs_with_one_seed_are_identical_through_arrivals_and_departures(wrap: bool) -> None:
    # parallel_seed_test stops at the first termination (a departure); this goes on to the end
    make = (lambda: FixedSlots(_par("churn"), 2)) if wrap else (lambda: _par("churn"))
    a, b = _masked_run(make, 42), _masked_run(make, 42)
    assert data_equivalence(a, b)
    first = set(a[0][0])
    later = {agent for entry in a[1:] if len(entry) > 2 for agent in entry[1]} - first
    assert wrap or len(later) >= 2  # agents arrived after the reset (and left: the run goes to the end)


def test_state_test_passes_and_the_state_is_fixed_fresh_and_seeded() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning of PettingZoo's state test either
        state_test(hydra_v0.env(preset="churn", dataset=TINY), _par("churn"), num_cycles=10)
    env = _par("churn")
    with pytest.raises(RuntimeError, match="reset"):
        env.state()
    width = len(SLOT_FEATURES)
    assert env.state_space.shape == (len(EGO_STATE_FEATURES) + env.config.max_agents * width,)
    assert len(env.global_state.columns) == env.state_space.shape[0]
    env.reset(seed=3)
    while env.agents:
        state = env.state()
        assert env.state_space.contains(state) and state.dtype == np.float32
        for i, a in enumerate(env.possible_agents[1:]):
            row = state[len(EGO_STATE_FEATURES) + i * width:][:width]
            assert (row[SLOT_FEATURES.index("active")] == 1.0) == (a in env.agents)
            assert a in env.agents or not row.any()
        state[:] = 7.0  # a fresh array: writing it changes nothing
        assert not np.shares_memory(state, env.state()) and env.state_space.contains(env.state())
        env.step({a: env.action_space(a).sample() for a in env.agents})


def test_fixed_slots_share_the_envs_state() -> None:
    env = FixedSlots(_par("churn"), 2)
    env.reset(seed=1)
    assert env.state_space == env.env.state_space
    np.testing.assert_array_equal(env.state(), env.env.state())


def test_action_masks_are_numpy_and_the_ego_space_samples_under_the_flat_mask() -> None:
    env = _par("latent")
    obs, _ = env.reset(seed=0)
    for a in env.agents:
        mask = obs[a]["action_mask"]
        assert isinstance(mask, np.ndarray) and mask.ndim == 1 and mask.dtype == np.int8
        assert env.observation_space(a)["action_mask"].contains(mask)
    space = env.action_space("ego")
    assert isinstance(space, EgoActionSpace) and space == EgoActionSpace()
    only = np.array([0, 0, 1, 1, 0], dtype=np.int8)  # AG_PGO, smoothing off
    assert all(np.array_equal(space.sample(mask=only), [2, 0]) for _ in range(20))
    assert np.array_equal(space.sample(mask=split_ego_mask(only)), [2, 0])  # Gymnasium's tuple still works
    prob = np.array([0.0, 1.0, 0.0, 0.0, 1.0])
    assert np.array_equal(space.sample(probability=prob), [1, 1])
    with pytest.raises(ValueError, match="flat vector of 5"):
        space.sample(mask=np.ones(3, dtype=np.int8))


def test_reset_seeds_every_agents_spaces_apart_from_the_envs_generator() -> None:
    a, b = _par("churn"), _par("churn")
    a.reset(seed=9)
    b.reset(seed=9)
    late = a.possible_agents[7]
    assert all(data_equivalence(a.action_space(x).sample(), b.action_space(x).sample()) for x in (late, "ego"))
    c = _par("churn")
    c.reset(seed=9)
    for x in c.possible_agents:  # drawing from the spaces leaves the env's own stream alone
        c.action_space(x).sample()
    assert c._rng.bit_generator.state == b._rng.bit_generator.state


@pytest.mark.parametrize(("name", "slots", "expected"), [
    ("hydra_v0", 4, "hydra_fixed4_v0"), ("hydra_v12", 2, "hydra_fixed2_v12"), ("custom", 3, "custom_fixed3"),
])
def test_fixed_slots_name_keeps_the_version_suffix_last(name: str, slots: int, expected: str) -> None:
    assert fixed_slots_name(name, slots) == expected
