"""A user's detector or fusion operator as a plug-in (issue 33, item 2): found, trusted, built, checked.

Two entry-point groups, as for policies (:mod:`hydra_env.core.plugins`' trust rules):

* :data:`DETECTOR_GROUP` (``hydra_env.detectors``): ``name = "module:factory"``, the factory (a class
  or a function) returning a :class:`~hydra_env.perception.protocols.DetectorModel`;
* :data:`FUSION_GROUP` (``hydra_env.fusion``): a factory of a
  :class:`~hydra_env.perception.protocols.FusionOperator`.

:func:`load_plugin` takes an entry point's name, or a ``module:factory`` whose module the caller
allowed; imports nothing else; calls the factory with the caller's keyword arguments (and
``device="cpu"`` / ``"cuda:0"`` when a device is given: the env always gives its own); and runs the
protocol check on what it returns, so a plug-in with a wrong grid, channel count or output is
refused before any env uses it, in one line naming it (:class:`~hydra_env.perception.protocols.PluginError`).
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable
from typing import Any

from hydra_env.core.plugins import TARGET, check_allow_modules, installed, trusted
from hydra_env.perception.protocols import PluginError, check_detector, check_fusion_operator
from hydra_env.perception.types import ModelInfo

__all__ = ["DETECTOR_GROUP", "FUSION_GROUP", "PLUGIN_GROUPS", "load_plugin", "plugins"]

DETECTOR_GROUP = "hydra_env.detectors"
"""Entry-point group of detector plug-ins."""
FUSION_GROUP = "hydra_env.fusion"
"""Entry-point group of stage-1 fusion-operator plug-ins."""
PLUGIN_GROUPS = {"detector": DETECTOR_GROUP, "fusion operator": FUSION_GROUP}
"""Plug-in kinds and their groups."""


def plugins(kind: str) -> dict[str, str]:
    """The installed plug-ins of ``kind`` (``"detector"`` or ``"fusion operator"``), ``{name: "module:attr"}``;
    nothing is imported."""
    return installed(_group(kind))


def _group(kind: str) -> str:
    if kind not in PLUGIN_GROUPS:
        raise ValueError(f"plug-in kind must be one of {sorted(PLUGIN_GROUPS)}; got {kind!r}")
    return PLUGIN_GROUPS[kind]


def load_plugin(kind: str, name: str, allow_modules: Iterable[str] = (), *, ego: ModelInfo | None = None,
                device: str | None = None, **kwargs: Any) -> Any:
    """The plug-in model ``name`` of ``kind``, built with ``kwargs`` (plus ``device=device`` when
    given, where its maps must then come back) and checked against its protocol (a fusion operator
    also against the ``ego``'s card). ``name``: an installed entry point of the kind's group, or
    ``module:factory`` of a module in ``allow_modules``; anything else is refused before an import
    (:class:`PluginError`)."""
    group = _group(kind)
    allow = check_allow_modules(allow_modules)
    found = installed(group)
    target = found.get(name, name)
    m = TARGET.fullmatch(target) if isinstance(target, str) else None
    if m is None:
        raise PluginError(f"{kind} plug-in {name!r} is neither an installed entry point of group {group!r} "
                          f"(installed: {sorted(found)}) nor module:factory")
    if not trusted(target, group, allow):
        raise PluginError(f"{kind} plug-in {name!r}: module {m.group('module')!r} is not allowed and was not "
                          f"imported; install it as an entry point of group {group!r}, or allow the module "
                          f"(allow_modules=({m.group('module')!r},), --allow-module)")
    try:
        factory = getattr(importlib.import_module(m.group("module")), m.group("attr"))
    except (ImportError, AttributeError) as exc:
        raise PluginError(f"{kind} plug-in {name!r}: cannot import {target!r} ({exc})") from None
    if not callable(factory):
        raise PluginError(f"{kind} plug-in {name!r}: {target!r} is a {type(factory).__name__}, not a factory")
    if device is not None:
        kwargs = {**kwargs, "device": str(device)}
    try:
        model = factory(**kwargs)
    except Exception as exc:  # noqa: BLE001 - a user's constructor: name it, keep one line
        raise PluginError(f"{kind} plug-in {name!r}: {target}(**{sorted(kwargs)}) failed: "
                          f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc
    if kind == "detector":
        check_detector(model, name, device)
    else:
        check_fusion_operator(model, name, ego, device)
    return model
