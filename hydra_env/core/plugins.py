"""The trust rules every plug-in follows (policies, detectors, fusion operators): what may be imported.

Code from a user enters by one of two doors, and by no other: an **entry point** of an installed
package in the plug-in's group (installing it is the user's consent; :func:`installed` reads the
metadata and imports nothing), or a ``module:attr`` target whose module the caller names exactly in
``allow_modules`` (``--allow-module`` on the command line). :func:`trusted` says whether a target
passes; nothing else in hydra-env imports a module named by a string (``docs/trust.md``).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from importlib.metadata import entry_points

__all__ = ["ENTRY_POINT_NAME", "MAX_PLUGIN_NAME", "MODULE_NAME", "PLUGIN_MODEL_PREFIX", "TARGET", "check_allow_modules", "installed",
           "is_plugin_model", "is_plugin_target", "plugin_target", "trusted"]

MODULE_NAME = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
"""A dotted module name (``mypkg.router``)."""

TARGET = re.compile(r"(?P<module>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*):(?P<attr>[A-Za-z_]\w*)")
"""A ``module:attr`` target."""

ENTRY_POINT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
"""The name of a plug-in's entry point (``tiny-pp``, ``mpda``): what a config may name it by."""

MAX_PLUGIN_NAME = 256
"""Longest plug-in name a config may give (an entry point's name or ``module:attr``)."""

PLUGIN_MODEL_PREFIX = "plugin:"
"""How an ``AgentSpec.model`` names a detector plug-in instead of a zoo model (``"plugin:tiny-pp"``);
a zoo name has no ``:``, so the two never collide."""


def is_plugin_target(name: object) -> bool:
    """Whether ``name`` can name a plug-in: an entry point's name, or ``module:attr`` (which of them
    is installed or allowed is :func:`trusted`'s question, asked when it is loaded)."""
    return (isinstance(name, str) and len(name) <= MAX_PLUGIN_NAME
            and (ENTRY_POINT_NAME.fullmatch(name) is not None or TARGET.fullmatch(name) is not None))


def is_plugin_model(name: object) -> bool:
    """Whether an agent's ``model`` names a detector plug-in (``"plugin:NAME"``, NAME as
    :func:`is_plugin_target` allows)."""
    return (isinstance(name, str) and name.startswith(PLUGIN_MODEL_PREFIX)
            and is_plugin_target(name[len(PLUGIN_MODEL_PREFIX):]))


def plugin_target(model: str) -> str:
    """The plug-in named by an agent's ``model`` ``"plugin:NAME"``: ``NAME``."""
    if not is_plugin_model(model):
        raise ValueError(f"{model!r} does not name a detector plug-in ('plugin:NAME', NAME an entry point of group "
                         "'hydra_env.detectors' or module:factory)")
    return model[len(PLUGIN_MODEL_PREFIX):]


def installed(group: str) -> dict[str, str]:
    """The entry points of ``group`` in the installed packages, ``{name: "module:attr"}``; nothing is imported."""
    return {ep.name: f"{ep.module}:{ep.attr}" if ep.attr else ep.value for ep in entry_points(group=group)}


def check_allow_modules(allow_modules: Iterable[str]) -> tuple[str, ...]:
    """``allow_modules`` as a tuple of dotted module names (``ValueError`` naming a bad one)."""
    if isinstance(allow_modules, str):
        raise ValueError(f"allow_modules must be a sequence of module names, not the string {allow_modules!r}")
    out = tuple(allow_modules)
    for m in out:
        if not isinstance(m, str) or MODULE_NAME.fullmatch(m) is None:
            raise ValueError(f"allow_modules entry {m!r} is not a dotted module name like 'mypkg.router'")
    return out


def trusted(target: str, group: str, allow_modules: tuple[str, ...], builtin: Iterable[str] = ()) -> bool:
    """Whether ``target`` (``module:attr``) may be imported: one of ``builtin``, an installed entry
    point's target in ``group``, or of a module named exactly in ``allow_modules`` (a package's
    submodules must be named too)."""
    if target in set(builtin) or target in installed(group).values():
        return True
    return target.partition(":")[0] in allow_modules
