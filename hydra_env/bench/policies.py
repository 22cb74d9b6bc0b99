"""Policy registry of the benchmark: names -> ``module:Class`` import strings (+ keyword arguments).

``hydra_env`` never imports ``policies`` or ``baselines`` at import time (DESIGN.md: dependencies
point down); the runner resolves these strings in its workers. Any ``package.module:Class`` with
optional ``key=value`` arguments also works, so users benchmark their own FusionPolicy:
``--policies hydra late mypkg.router:MyRouter(tau=0.3)``.
"""

from __future__ import annotations

import ast
import importlib
import re
from dataclasses import dataclass, field
from typing import Any

__all__ = ["POLICIES", "PolicySpec", "parse_policy"]

POLICIES: dict[str, tuple[str, dict[str, Any]]] = {
    "no_fusion": ("baselines.simple:NoFusion", {}),
    "late": ("baselines.simple:LateFusion", {}),
    "intermediate": ("baselines.simple:IntermediateFusion", {}),
    "coalign": ("baselines.simple:CoAlignPolicy", {}),
    "metadata": ("baselines.simple:MetadataRouter", {}),
    "hydra": ("policies.hydra:HyDRA", {}),
    "hydra_coalign": ("policies.hydra:HyDRA", {"alignment": 1}),
    "hydra_noalign": ("policies.hydra:HyDRA", {"alignment": 0}),
    "hydra_smooth": ("policies.hydra:HyDRA", {"smoothing": True}),
    "late_agpgo": ("baselines.simple:LateFusion", {"alignment": 2}),
    "learned": ("policies.learned_router:LearnedRouter", {}),
}
"""Built-in policies. ``hydra_noalign`` / ``late_agpgo`` are the ablation's classifier/AG-PGO cells;
``learned`` is the shipped PPO router (``policies/weights/router-churn``)."""

_SPEC = re.compile(r"^(?P<target>[\w.:]+?)(?:\((?P<args>.*)\))?$")


@dataclass(frozen=True)
class PolicySpec:
    """A policy to instantiate in a worker: display ``name``, ``module:Class`` target, kwargs."""

    name: str
    target: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def build(self) -> Any:
        module, _, cls = self.target.partition(":")
        try:
            obj = getattr(importlib.import_module(module), cls)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"policy {self.name!r}: cannot import {self.target!r} ({exc})") from exc
        try:
            return obj(**self.kwargs)
        except TypeError as exc:
            raise ValueError(f"policy {self.name!r}: bad arguments {self.kwargs} for {self.target} ({exc})") from exc


def parse_policy(text: str) -> PolicySpec:
    """``hydra``, ``hydra(tau=0.3)`` or ``pkg.mod:Class(key=value, ...)`` -> PolicySpec."""
    m = _SPEC.match(text.strip())
    if m is None:
        raise ValueError(f"cannot parse policy {text!r}; use NAME, NAME(key=value, ...) or module:Class(...)")
    target, args = m.group("target"), m.group("args")
    kwargs: dict[str, Any] = {}
    if args:
        try:
            call = ast.parse(f"f({args})", mode="eval").body
            assert isinstance(call, ast.Call) and not call.args
            kwargs = {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
        except (SyntaxError, ValueError, AssertionError) as exc:
            raise ValueError(f"policy {text!r}: arguments must be key=literal pairs") from exc
    if ":" not in target:
        if target not in POLICIES:
            raise ValueError(f"unknown policy {target!r}; built-in: {sorted(POLICIES)} (or module:Class)")
        builtin, defaults = POLICIES[target]
        return PolicySpec(text.strip() if args else target, builtin, {**defaults, **kwargs})
    return PolicySpec(text.strip(), target, kwargs)
