"""Policy registry of the benchmark: names -> ``module:Class`` import strings (+ keyword arguments).

``hydra_env`` never imports ``policies`` (docs/design.md: dependencies point down;
``tests/test_public_api.py`` walks every module's imports); the runner resolves these strings in
its workers. A policy string is ``NAME``, ``NAME(key=literal, ...)`` or
``package.module:Class(key=literal, ...)``; it never runs code of its own, and what it may import
is restricted (a string from a command line or a config file must not be a way to run arbitrary
code):

* ``NAME``: a built-in policy (:data:`POLICIES`) or a plugin, an entry point of the group
  ``hydra_env.policies`` (:data:`ENTRY_POINT_GROUP`) that an installed package declares, e.g. in its
  ``pyproject.toml``::

      [project.entry-points."hydra_env.policies"]
      my_router = "mypkg.router:MyRouter"

  then ``--policies hydra late my_router(tau=0.3)``. This is the documented way to add policies.
* ``module:Class``: the target of a built-in or plugin policy, or a class of a module the caller
  allowed explicitly: ``hydra-env bench --allow-module mypkg.router --policies
  "mypkg.router:MyRouter(tau=0.3)"`` or ``parse_policy(text, allow_modules=("mypkg.router",))``.
  A module that is not allowed is never imported (no import side effects). The attribute must be a
  class with FusionPolicy's members (``name``, ``reset``, ``act``), checked statically before
  anything is called.

Arguments are Python literals only (``ast.literal_eval``); strings are at most
:data:`MAX_POLICY_LENGTH` characters. Their types and values are the policy constructors' to check
(``policies.base.check_number`` and friends: a bool is not a number, a string is not a bool). A list
of policies (:func:`parse_policies`: ``--policies``, a sweep's ``policies``) must name each policy
once: the name labels its rows of the tables. Every refusal is a ``ValueError`` naming the policy
string and what is allowed.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from hydra_env.collab.occupancy import BOX_FILTER_DENSITY
from hydra_env.core.plugins import TARGET, installed, trusted
from hydra_env.core.plugins import check_allow_modules as _check_allow_modules

__all__ = ["E2E_ALIGNERS", "E2E_MODEL", "ENTRY_POINT_GROUP", "FUSION_POLICY_MEMBERS", "HEAL_ALIGNERS",
           "MAX_POLICY_LENGTH", "POLICIES", "POLICY_ENVS", "PolicySpec", "parse_policies", "parse_policy",
           "plugin_policies"]

POLICIES: dict[str, tuple[str, dict[str, Any]]] = {
    "no_fusion": ("policies.baselines:NoFusion", {}),
    "late": ("policies.baselines:LateFusion", {}),
    "intermediate": ("policies.baselines:IntermediateFusion", {}),
    "coalign": ("policies.baselines:CoAlignPolicy", {}),
    "metadata": ("policies.baselines:MetadataRouter", {}),
    "hydra": ("policies.hydra:HyDRA", {}),
    "hydra_coalign": ("policies.hydra:HyDRA", {"alignment": 1}),
    "hydra_noalign": ("policies.hydra:HyDRA", {"alignment": 0}),
    "hydra_smooth": ("policies.hydra:HyDRA", {"smoothing": True}),
    "late_agpgo": ("policies.baselines:LateFusion", {"alignment": 2}),
    "intermediate_agpgo": ("policies.baselines:IntermediateFusion", {"alignment": 2}),
    "learned": ("policies.learned_router:LearnedRouter", {}),
    "heal": ("policies.baselines:IntermediateFusion", {}),
    "hydra_heal": ("policies.hydra:HyDRA", {}),
    "e2e": ("policies.baselines:IntermediateFusion", {}),
    "oracle": ("policies.oracle:Oracle", {}),
    "where2comm": ("policies.comm_aware:Where2comm", {}),
    "where2comm_0.1": ("policies.comm_aware:Where2comm", {"threshold": 0.1}),
    "late_budget": ("policies.comm_aware:LateUnderBudget", {}),
    "hydra_bytes": ("policies.comm_aware:ByteAwareHyDRA", {}),
    "learned_comm": ("policies.learned_router:CommRouter", {}),
    "codefilling": ("policies.learned_codecs:CodeFilling", {}),
    "learned_codec": ("policies.learned_codecs:LearnedCodec", {}),
    "learned_codec_8": ("policies.learned_codecs:LearnedCodec", {"ratio": 8}),
    "softap_guard": ("policies.defenses:SoftAPGuard", {}),
    "consensus": ("policies.defenses:Consensus", {}),
    "occupancy_guard": ("policies.defenses:OccupancyGuard", {}),
    "pose_guard": ("policies.defenses:PoseGuard", {}),
    "oracle_guard": ("policies.defenses:AttackOracle", {}),
    "oracle_fuse": ("policies.defenses:AttackOracle", {"route": "intermediate"}),
    "pose_repair": ("policies.hydra:HyDRA", {}),
    "learned_guard": ("policies.learned_router:GuardRouter", {}),
    "occupancy_filter": ("policies.hydra:HyDRA", {}),
    "repair": ("policies.hydra:HyDRA", {}),
}
"""Built-in policies. ``hydra_noalign`` / ``late_agpgo`` are the ablation's classifier/AG-PGO cells, and
``intermediate`` / ``intermediate_agpgo`` its other reading of "no classifier" (everyone INTERMEDIATE);
``learned`` is the shipped PPO router (``policies/weights/router-churn``). ``heal``, ``hydra_heal``
and ``e2e`` play under the env settings of :data:`POLICY_ENVS` (the trained baselines' models).
``oracle`` is privileged, an upper bound and not a router: each frame it plays every route combination
and alignment from a snapshot of the env and keeps the best (``policies/oracle.py``, ``docs/benchmarks.md``).
``where2comm`` / ``where2comm_0.1`` (its sparse route at threshold 0.01 / 0.1), ``late_budget`` and
``hydra_bytes`` weigh bytes: they need an env under links with codec routes (``--experiment comm``);
so do ``codefilling`` (everyone INTERMEDIATE through the ``codebook@256`` route, CodeFilling's codebook)
and ``learned_codec`` / ``learned_codec_8`` (through ``learned@4`` / ``learned@8``, the 1x1 compressor).
``softap_guard``, ``consensus``, ``occupancy_guard`` and ``pose_guard`` are the defenses against lying
collaborators (``policies/defenses.py``, ``--experiment attack``); ``occupancy_guard`` plays with the
ego's ray evidence observed, ``occupancy_filter`` is HyDRA with the env's box-level occupancy filter
on (``EnvConfig.occupancy_filter`` at ``collab.occupancy.BOX_FILTER_DENSITY``; :data:`POLICY_ENVS`).
``oracle_guard`` is privileged like ``oracle``: HyDRA with the true attackers DROPped, the bound of
every DROP-based defense; ``oracle_fuse`` fuses their maps instead (INTERMEDIATE whatever HyDRA's
classifier says), the bound of keeping them. ``pose_repair`` is HyDRA with the env's pose check on
(``EnvConfig.pose_check``: a collaborator whose boxes contradict its report is fused where they
say). ``repair`` is HyDRA with both, the pose check and the box filter: it DROPs no one and mends
what it can. ``learned_guard`` is the PPO router trained with liars in the arrival mix and a
misjudge cost in its reward
(``policies/weights/router-attack``, the ``"guard"`` view with the ego's ray evidence)."""

HEAL_ALIGNERS: tuple[str, ...] = ("heal-pp-d0-s7", "heal-pp-d1-s1", "heal-pp-d2-s2", "heal-second-d0-s3",
                                  "heal-voxelnet-d0-s4")
"""HEAL's backward-aligned kinds, one aligner each to the ego's frozen ``pp-d0-s0``
(``hydra-env train-aligner``)."""
E2E_MODEL = "e2e-pp-d0-s0"
"""The E2E baseline's collaborative model (fusion net and head trained jointly with its aligners)."""
E2E_ALIGNERS: tuple[str, ...] = tuple("e2e-" + a.removeprefix("heal-") for a in HEAL_ALIGNERS)
"""The E2E baseline's per-kind aligners (``hydra-env train-e2e``), trained with :data:`E2E_MODEL`."""

_BOX_FILTER = {"occupancy_filter": BOX_FILTER_DENSITY}
_POSE_CHECK = {"pose_check": 1.5}

POLICY_ENVS: dict[str, dict[str, Any]] = {
    "heal": {"feature_aligners": HEAL_ALIGNERS},
    "hydra_heal": {"feature_aligners": HEAL_ALIGNERS},
    "e2e": {"ego_model": E2E_MODEL, "feature_aligners": E2E_ALIGNERS},
    "occupancy_guard": {"observe_ray_evidence": True},
    "learned_guard": {"observe_ray_evidence": True},
    "occupancy_filter": _BOX_FILTER,
    "pose_repair": _POSE_CHECK,
    "repair": {**_POSE_CHECK, **_BOX_FILTER},
}
"""EnvConfig fields a built-in policy is played under (the bench builds one env per distinct set):
``heal`` is everyone INTERMEDIATE with HEAL's aligners, ``hydra_heal`` HyDRA's routing with them
(the domain classifier then sees aligned kinds), ``e2e`` everyone INTERMEDIATE through the E2E model."""

ENTRY_POINT_GROUP = "hydra_env.policies"
"""Entry-point group of plugin policies: ``name = "module:Class"`` (a built-in name wins over a plugin's)."""

MAX_POLICY_LENGTH = 1024
"""Longest accepted policy string (characters): longer ones are refused before parsing, so a
pathological string cannot exhaust the parser's memory or recursion."""

FUSION_POLICY_MEMBERS: tuple[str, ...] = ("name", "reset", "act")
"""What ``policies.base.FusionPolicy`` requires; checked on a class before it is instantiated
(``hydra_env`` cannot import ``policies``, so the protocol is checked structurally)."""

_SPEC = re.compile(r"^(?P<target>[\w.:]+?)(?:\((?P<args>.*)\))?$", re.DOTALL)
_TARGET = TARGET
_MISSING = object()


def _short(text: str, limit: int = 200) -> str:
    """``text`` for an error message: repr'd, cut to ``limit`` characters with its length noted."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


def plugin_policies() -> dict[str, str]:
    """Installed plugin policies: entry points of :data:`ENTRY_POINT_GROUP`, ``{name: "module:attr"}``.

    Reads the installed packages' metadata only; nothing is imported.
    """
    return installed(ENTRY_POINT_GROUP)


def _allowed(what: str) -> str:
    """What a policy string may be, for error messages (``what``: the module to suggest allowing)."""
    plugins = sorted(plugin_policies())
    return (f"allowed: the built-in policies {sorted(POLICIES)}; plugin policies {plugins} (entry points of "
            f"group {ENTRY_POINT_GROUP!r}); or module:Class of a module allowed with --allow-module {what} "
            f"(Python: allow_modules=({what!r},)), the class implementing FusionPolicy")


def _trusted(target: str, allow_modules: tuple[str, ...]) -> bool:
    """Whether ``target`` (``module:Class``) may be imported: a built-in or plugin policy's target,
    or a module named exactly in ``allow_modules`` (:func:`hydra_env.core.plugins.trusted`)."""
    return trusted(target, ENTRY_POINT_GROUP, allow_modules, (t for t, _ in POLICIES.values()))


def _fusion_policy_gaps(cls: type) -> list[str]:
    """The FusionPolicy members ``cls`` lacks, found statically (``inspect.getattr_static``: no
    descriptor, property or metaclass code runs)."""
    gaps = []
    for member in ("reset", "act"):
        attr = inspect.getattr_static(cls, member, _MISSING)
        if attr is _MISSING or not (callable(attr) or isinstance(attr, (staticmethod, classmethod))):
            gaps.append(f"method {member}()")
    name = inspect.getattr_static(cls, "name", _MISSING)
    annotated = any("name" in vars(k).get("__annotations__", {}) for k in cls.__mro__)
    if not (isinstance(name, (str, property)) or (name is _MISSING and annotated)):
        gaps.append("a str attribute 'name'")
    return gaps


@dataclass(frozen=True)
class PolicySpec:
    """A policy to instantiate in a worker: display ``name``, ``module:Class`` target, kwargs, and
    the modules the caller allowed beyond the built-in and plugin policies (travels to the worker)."""

    name: str
    target: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    allow_modules: tuple[str, ...] = ()
    env: tuple[tuple[str, Any], ...] = ()
    """EnvConfig fields the policy is played under (:data:`POLICY_ENVS`; empty: the job's env)."""

    def resolve(self) -> type:
        """The policy class of :attr:`target`, after checking that its module may be imported and
        that it is a class implementing FusionPolicy; nothing of it is called. ``ValueError`` else."""
        m = _TARGET.fullmatch(self.target)
        if m is None:
            raise ValueError(f"policy {_short(self.name)}: target {_short(self.target)} is not module:Class")
        module, attr = m.group("module"), m.group("attr")
        if not _trusted(self.target, _check_allow_modules(self.allow_modules)):
            raise ValueError(f"policy {_short(self.name)}: cannot import module {module!r}: it is not allowed; "
                             f"{_allowed(module)}")
        try:
            obj = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ValueError(f"policy {_short(self.name)}: cannot import {self.target!r} ({exc})") from exc
        if not isinstance(obj, type):
            raise ValueError(f"policy {_short(self.name)}: {self.target!r} is a {type(obj).__name__}, not a class "
                             f"implementing FusionPolicy; nothing was called")
        gaps = _fusion_policy_gaps(obj)
        if gaps:
            raise ValueError(f"policy {_short(self.name)}: class {self.target!r} does not implement FusionPolicy "
                             f"(lacks {', '.join(gaps)}); nothing was called")
        return obj

    def build(self) -> Any:
        """An instance of the policy class (:meth:`resolve`) with :attr:`kwargs`."""
        cls = self.resolve()
        try:
            policy = cls(**self.kwargs)
        except (TypeError, OverflowError) as exc:
            raise ValueError(f"policy {_short(self.name)}: bad arguments {self.kwargs} for {self.target} ({exc})") from exc
        if not isinstance(getattr(policy, "name", None), str):
            raise ValueError(f"policy {_short(self.name)}: {self.target} instances must have a str 'name'; "
                             f"got {getattr(policy, 'name', None)!r}")
        return policy


def _parse_kwargs(text: str, args: str) -> dict[str, Any]:
    """``key=literal, ...`` -> dict; anything else (calls, names, ``**x``, positional) is refused."""
    try:
        call = ast.parse(f"f({args})", mode="eval").body
        if not isinstance(call, ast.Call) or call.args or any(kw.arg is None for kw in call.keywords):
            raise ValueError("positional or ** arguments")
        return {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
    except (SyntaxError, ValueError, TypeError, RecursionError, MemoryError) as exc:
        raise ValueError(f"policy {_short(text)}: arguments must be key=literal pairs ({type(exc).__name__})") from None


def _named(text: str, target: str, kwargs: dict[str, Any], has_args: bool) -> PolicySpec:
    """The spec of a built-in or plugin policy ``target`` (a name)."""
    display = text if has_args else target
    if target in POLICIES:
        builtin, defaults = POLICIES[target]
        return PolicySpec(display, builtin, {**defaults, **kwargs}, env=tuple(POLICY_ENVS.get(target, {}).items()))
    plugins = plugin_policies()
    if target in plugins:
        return PolicySpec(display, plugins[target], kwargs)
    raise ValueError(f"unknown policy {_short(target)}; {_allowed('MODULE')}")


def parse_policy(text: str, allow_modules: Iterable[str] = ()) -> PolicySpec:
    """``hydra``, ``hydra(tau=0.3)``, a plugin's name, or ``pkg.mod:Class(key=value, ...)`` -> PolicySpec.

    ``allow_modules``: modules (exact dotted names) whose classes ``module:Class`` may name beyond
    the built-in and plugin policies. Nothing is imported here: :meth:`PolicySpec.build` does it,
    in the worker, after the same checks.
    """
    if not isinstance(text, str):
        raise ValueError(f"a policy must be a string; got {type(text).__name__} {text!r:.80}")
    if len(text) > MAX_POLICY_LENGTH:
        raise ValueError(f"policy {_short(text)} is too long: at most {MAX_POLICY_LENGTH} characters")
    allowed = _check_allow_modules(allow_modules)
    text = text.strip()
    m = _SPEC.match(text)
    if m is None:
        raise ValueError(f"cannot parse policy {_short(text)}; use NAME, NAME(key=value, ...) or module:Class(...)")
    target, args = m.group("target"), m.group("args")
    kwargs = _parse_kwargs(text, args) if args else {}
    if ":" not in target:
        return _named(text, target, kwargs, bool(args))
    t = _TARGET.fullmatch(target)
    if t is None:
        raise ValueError(f"policy {_short(text)}: {target!r} is not module:Class (dotted module, one class name)")
    module = t.group("module")
    if not _trusted(target, allowed):
        raise ValueError(f"policy {_short(text)}: cannot import module {module!r}: it is not allowed; {_allowed(module)}")
    return PolicySpec(text, target, kwargs, (module,) if module in allowed else ())


def parse_policies(texts: Iterable[str], allow_modules: Iterable[str] = ()) -> tuple[PolicySpec, ...]:
    """:func:`parse_policy` of each of ``texts``; ``ValueError`` when two give the same policy name
    (``late late``, or ``hydra`` and ``hydra()``): each name labels one policy's rows of the tables,
    so a repeated name would mix two policies' episodes. Checked here, before any job is built."""
    if isinstance(texts, str):
        raise ValueError(f"policies must be a sequence of policy strings, not the string {_short(texts)}")
    allowed = _check_allow_modules(allow_modules)
    specs: list[PolicySpec] = []
    first: dict[str, str] = {}
    for text in texts:
        spec = parse_policy(text, allowed)
        if spec.name in first:
            raise ValueError(f"policy name {_short(spec.name)} is given twice (as {_short(first[spec.name])} and "
                             f"{_short(text)}): each policy must be named once, its name labels its rows of the tables")
        first[spec.name] = text
        specs.append(spec)
    return tuple(specs)
