"""``docs/design.md`` names, for one step, each function it passes through: every name it cites in
that walk-through exists in the code (a renamed or moved function makes the doc fail here)."""

from __future__ import annotations

import importlib
import re

import pytest
from conftest import ROOT

WALKED = ("hydra_env.env.parallel_env", "hydra_env.env.pipeline", "hydra_env.env.messages", "hydra_env.env.reward",
          "hydra_env.env.churn", "hydra_env.env.spaces", "hydra_env.env.types", "hydra_env.collab.alignment",
          "hydra_env.collab.late", "hydra_env.collab.merge", "hydra_env.collab.smoothing",
          "hydra_env.perception.collaborative", "hydra_env.perception.adapt", "hydra_env.core.ranges",
          "hydra_env.metrics", "hydra_env.config", "hydra_env.env.attacks", "hydra_env.collab.attacks",
          "hydra_env.collab.occupancy", "hydra_env.perception.adversarial", "hydra_env.env.suspicion",
          "hydra_env.perception.protocols")
"""The modules one step runs through (the doc's walk-through names their functions and classes)."""


def _walkthrough() -> str:
    text = (ROOT / "docs" / "design.md").read_text()
    start = text.index("## One step, function by function")
    return text[start:text.index("\n## ", start + 1)]


def _cited_names() -> list[str]:
    """Backticked identifiers of the walk-through: ``name`` or ``Class.member`` (file paths, calls with
    arguments and literals left out)."""
    names = re.findall(r"`([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)?)`", _walkthrough())
    return sorted({n for n in names if not n.endswith(".py")})


def _resolves(name: str) -> bool:
    """Whether ``name`` is a function, class, member, enum value or field of a module of the step
    (``env.X``: an attribute the env sets on itself)."""
    import builtins
    import dataclasses
    import inspect

    from hydra_env.config import EnvConfig
    from hydra_env.env import parallel_env
    from hydra_env.env.types import Alignment, Collaborator, Route

    modules = [importlib.import_module(m) for m in WALKED]
    head, _, member = name.partition(".")
    if head == "env" and member:
        return re.search(rf"\bself\.{member}\b", inspect.getsource(parallel_env.HydraParallelEnv)) is not None
    if member:  # Class.member
        return any(hasattr(getattr(m, head), member) for m in modules if hasattr(m, head))
    owners = [*modules, parallel_env.HydraParallelEnv, *(getattr(m, "FusionPipeline", None) for m in modules),
              *(getattr(m, "MessageCache", None) for m in modules), Alignment, Route]
    fields = {f.name for cls in (EnvConfig, Collaborator) for f in dataclasses.fields(cls)}
    return any(o is not None and hasattr(o, name) for o in owners) or name in fields or hasattr(builtins, name)


def test_the_walkthrough_cites_enough_to_follow_a_step() -> None:
    names = _cited_names()
    assert len(names) > 40
    for needed in ("_parse_actions", "FusionPipeline.run", "_stage1", "_stage2", "PoseFilters.track", "score_step"):
        assert needed in names
    for stale in ("_fuse_and_score_v2", "FusionPipeline.stage3", "env.nothing", "MessageCache.stage1"):
        assert not _resolves(stale)  # a name that moved away would fail the test below


@pytest.mark.parametrize("name", _cited_names())
def test_every_function_the_walkthrough_cites_exists(name: str) -> None:
    assert _resolves(name), f"docs/design.md cites `{name}` in the step walk-through, but no module of the step has it"
