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

__all__ = ["MODULE_NAME", "TARGET", "check_allow_modules", "installed", "trusted"]

MODULE_NAME = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")
"""A dotted module name (``mypkg.router``)."""

TARGET = re.compile(r"(?P<module>[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*):(?P<attr>[A-Za-z_]\w*)")
"""A ``module:attr`` target."""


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
