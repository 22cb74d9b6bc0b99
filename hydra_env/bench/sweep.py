"""Sweep files: a benchmark grid in TOML (``hydra-env bench --sweep sweep.toml``), validated.

A sweep is presets x pose noises x worlds x seeds x frames (x churn settings on the ``churn``
preset), every episode played by every policy. Example::

    name = "router-study"
    description = "my router against HyDRA"
    presets = ["latent", "churn"]            # also heldout, scalability, homogeneous
    policies = ["late", "hydra", "hydra(tau=0.2)"]   # each policy name once
    noises = [0.0, 0.4]                      # pose noise sigmas, 0 <= sigma <= 100
    worlds = 5                               # world seeds first_world, first_world + 1, ... (1..10000)
    first_world = 4242                       # 0..2**32 - 1
    seeds = 1                                # episodes (sequences) per world (1..10000)
    frames = [20]                            # an integer or a list: one grid axis (1..10000 each)
    max_collaborators = 8                    # the scalability preset's 1..k H_P (k <= 128)

    [[churn]]                                # churn settings (need preset "churn"); each a grid value
    name = "fast"
    arrival_rate = 0.6                       # any of: arrival_rate, mean_lifetime ("none" or > 0),
    mean_lifetime = 4.0                      # leave_out_of_range, mix / initial (zoo model names)

    fusion = ["default", "mpda"]              # the ego's stage-1 fusion: its own ("default") or plug-ins
                                             # (EnvConfig.fusion_operator); each a grid value, tag fusion=NAME
    collaborators = ["plugin:tiny-pp", "pp-d1-s1", "pp-d0-s7"]   # the latent / arch presets' collaborators
                                             # (zoo names or detector plug-ins), tag kinds=...

    [[links]]                                # link settings (EnvConfig.link); each a grid value of every preset
    name = "100ms"                           # the tables' tag link=NAME
    async_mode = "real"                      # any of LINK_FIELDS (hydra_env.comm.link.LinkConfig's)
    async_overhead_ms = 100.0

Only ``presets``, ``policies`` and ``noises`` are required. Every defect is a :class:`SweepError`
(a ``ValueError``) of one line naming the file, the key, the value and what is allowed. The
built-in experiments are the sweep files shipped in ``hydra_env/bench/sweeps/``.

A sweep file is untrusted data:

* **It cannot allow a module.** A ``module:Class`` policy of a module that is neither a built-in
  nor a plugin policy's target needs ``--allow-module MODULE`` on the command line (Python:
  ``load_sweep(path, allow_modules=("mypkg.router",))`` or ``sweep_jobs(sweep, allow_modules=...)``);
  a file with an ``allow_modules`` key is refused, so that running someone's sweep file never
  imports code its author chose.
* **Its sizes are bounded before anything is built:** the file (:data:`MAX_SWEEP_BYTES`, read with
  :func:`hydra_env.core.files.read_regular_file`: a FIFO or a device is refused), the nesting of its
  arrays and inline tables (:data:`MAX_TOML_DEPTH`) and of its dotted keys (:data:`MAX_KEY_PARTS`,
  checked before the TOML parser runs), every list (:data:`MAX_AXIS_VALUES`), ``worlds``
  (:data:`MAX_WORLDS`), ``seeds`` (:data:`MAX_SEEDS`), ``frames`` (:data:`MAX_FRAMES`),
  ``max_collaborators`` (:data:`MAX_COLLABORATORS`), ``first_world`` (:data:`MAX_FIRST_WORLD`) and
  the grid's job count (:data:`MAX_JOBS`). :func:`check_grid` applies the same bounds to every
  grid, from a file, the command line or Python (:func:`hydra_env.bench.experiments.build_jobs`).
* **Types are strict:** a bool is not a number, a string is not a number, and a number too large
  for a float is refused like any other bad value (never an ``OverflowError``).
"""

from __future__ import annotations

import math
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from hydra_env.bench.jobs import BENCH_DATA_SEED, world_seeds
from hydra_env.bench.policy_strings import parse_policies
from hydra_env.core.checks import is_int, is_real
from hydra_env.core.files import UnsafeFileError, read_regular_file
from hydra_env.data.synthetic import MAX_FRAMES

__all__ = ["ATTACK_SETTINGS", "CHURN_FIELDS", "COLLABORATOR_PRESETS", "FUSION_DEFAULT", "HOMOGENEOUS_COUNTS",
           "LINK_CODECS", "LINK_FIELDS", "MAX_AXIS_VALUES", "MAX_COLLABORATORS", "MAX_FIRST_WORLD", "MAX_FRAMES", "MAX_JOBS", "MAX_KEY_PARTS", "MAX_SEEDS",
           "MAX_SWEEP_BYTES", "MAX_TOML_DEPTH", "MAX_WORLDS", "SWEEP_PRESETS", "ChurnSetting", "LinkSetting",
           "Sweep", "SweepError", "bound_error", "check_grid", "grid_jobs", "load_sweep", "parse_sweep",
           "plugin_axes_error"]

ATTACK_SETTINGS: tuple[str, ...] = ("none", "spoof", "remove", "perturb", "pose", "replay")
"""The ``attack`` preset's jobs per episode: attack-free first (the same agents and join order, all
honest), then one per attack of ``hydra_env.config.ATTACK_KINDS``."""

SWEEP_PRESETS = ("arch", "attack", "churn", "heldout", "homogeneous", "latent", "scalability")
"""Presets a sweep may name: the env's (``hydra_env.config.PRESETS``) and the bench's own settings."""

CHURN_FIELDS = ("arrival_rate", "mean_lifetime", "leave_out_of_range", "mix", "initial")
"""``ChurnConfig`` fields a churn setting may change (``pose_noise`` comes from the grid's noise)."""

LINK_FIELDS = ("bandwidth_mbps", "async_mode", "async_overhead_ms", "backbone_delay_ms", "loss_rate",
               "receive_budget_bytes")
"""``LinkConfig`` fields a link setting may set (the rest keep their defaults)."""

LINK_CODECS = ("fp16", "int8", "sparse", "sparse@0.1")
"""The codec routes (``EnvConfig.feature_codecs``) every job of a link setting offers its policies."""

FUSION_DEFAULT = "default"
"""The ``fusion`` axis's name for the ego model's own fusion net (``EnvConfig.fusion_operator=None``)."""

COLLABORATOR_PRESETS = ("arch", "latent")
"""Presets whose fixed collaborators ``collaborators`` (``--collaborators``) replaces."""

HOMOGENEOUS_COUNTS = (1, 2, 3)
"""Collaborator counts of the ``homogeneous`` setting (ego + k H_P, the paper's training range)."""

MAX_SWEEP_BYTES = 1 << 20
"""Largest sweep file read (1 MiB; the shipped ones are under 1 KiB): a larger one is refused unread."""
MAX_TOML_DEPTH = 8
"""Deepest nesting of arrays and inline tables in a sweep file (a sweep needs 1): deeper ones are
refused before the TOML parser would recurse into them (a ``RecursionError`` at a few hundred)."""
MAX_KEY_PARTS = 8
"""Most dotted parts of one key or table header (a sweep's keys have 1): the TOML parser's memory
grows with the square of a dotted key's length (16 KiB of ``a.a.a...`` take 250 MB)."""
MAX_AXIS_VALUES = 256
"""Most values of one list (presets, policies, noises, frames, churn settings, a churn mix)."""
MAX_WORLDS = 10_000
"""Most world seeds of a grid (``worlds``, ``--worlds``); docs/results.md's largest run plays 80."""
MAX_SEEDS = 10_000
"""Most episodes (sequences) per world (``seeds``, ``--seeds``; with ``--data`` the recorded dataset's
sequences); docs/results.md's largest run plays 3."""
MAX_COLLABORATORS = 128
"""Largest ``max_collaborators`` (the scalability preset's 1..k H_P; its scenes hold k + 2 CAVs)."""
MAX_FIRST_WORLD = 2**32 - 1
"""Largest ``first_world`` (a dataset seed; the bench's are 4242 and the held-out 7001)."""
MAX_JOBS = 100_000
"""Most jobs (episode settings) one grid expands to, counted before any is built; docs/results.md's
largest run has 480."""

_INT_BOUNDS: dict[str, tuple[int, int, str]] = {
    "worlds": (1, MAX_WORLDS, "MAX_WORLDS"),
    "seeds": (1, MAX_SEEDS, "MAX_SEEDS"),
    "frames": (1, MAX_FRAMES, "MAX_FRAMES"),
    "max_collaborators": (1, MAX_COLLABORATORS, "MAX_COLLABORATORS"),
    "first_world": (0, MAX_FIRST_WORLD, "MAX_FIRST_WORLD"),
}
"""The grid's integers: (lowest, highest, the bound's name in this module)."""


class SweepError(ValueError):
    """A defect of a sweep file, in one line."""


def _show(value: Any, limit: int = 80) -> str:
    """``repr(value)`` for a one-line message: cut to ``limit`` characters; an int too long to print
    (``sys.get_int_max_str_digits``) or a value nested too deeply is described instead."""
    try:
        text = repr(value)
    except ValueError:
        return f"<an int of {value.bit_length()} bits>" if isinstance(value, int) else f"<a {type(value).__name__}>"
    except RecursionError:
        return f"<a {type(value).__name__} nested too deeply to print>"
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def bound_error(key: str, value: Any) -> str | None:
    """Why ``value`` is not a valid ``key`` (``worlds``, ``seeds``, ``frames``, ``max_collaborators``,
    ``first_world``: an integer, not a bool, within its bound); None when it is."""
    low, high, name = _INT_BOUNDS[key]
    if is_int(value) and low <= value <= high:
        return None
    return f"must be an integer >= {low} and <= {high} (the bound hydra_env.bench.sweep.{name})"


def _number(value: Any) -> float | None:
    """``value`` as a finite float if it is a real number (not a bool) that fits one; else None."""
    if not is_real(value):
        return None
    try:
        number = float(value)
    except (OverflowError, ValueError, TypeError):
        return None
    return number if math.isfinite(number) else None


def grid_jobs(presets: Sequence[str], noises: Sequence[Any], worlds: int, seeds: int, frames: Sequence[int],
              max_collaborators: int, churn: Sequence[Any] = (), links: Sequence[Any] = (),
              fusion: Sequence[Any] = ()) -> int:
    """How many jobs the grid expands to (:func:`hydra_env.bench.experiments.build_jobs`), counted
    from its sizes alone: ``scalability`` is ``max_collaborators`` jobs per episode, ``homogeneous``
    one per :data:`HOMOGENEOUS_COUNTS`, ``churn`` one per churn setting; each link setting and each
    fusion operator repeats all."""
    per_episode = sum(max_collaborators if p == "scalability" else len(HOMOGENEOUS_COUNTS) if p == "homogeneous"
                      else max(1, len(churn)) if p == "churn" else len(ATTACK_SETTINGS) if p == "attack" else 1
                      for p in presets)
    return per_episode * len(noises) * worlds * seeds * len(frames) * max(1, len(links)) * max(1, len(fusion))


def plugin_axes_error(presets: Sequence[str], fusion: Sequence[Any], collaborators: Sequence[Any]) -> str | None:
    """Why the plug-in axes are not valid (``fusion``: distinct :data:`FUSION_DEFAULT` or plug-in names;
    ``collaborators``: 1 to :data:`MAX_COLLABORATORS` zoo names or ``"plugin:NAME"``, for a grid with a
    preset of :data:`COLLABORATOR_PRESETS`); None when they are. Names only: nothing is imported."""
    from hydra_env.core.names import is_model_name
    from hydra_env.core.plugins import is_plugin_model, is_plugin_target

    for v in fusion:
        if not (v == FUSION_DEFAULT or is_plugin_target(v)):
            return (f"fusion = {_show(v)}: each value must be {FUSION_DEFAULT!r} (the ego model's own fusion) or a "
                    "fusion-operator plug-in (an entry point name of group 'hydra_env.fusion', or module:factory)")
    if len(set(fusion)) < len(fusion):
        return f"fusion = {_show(list(fusion))}: duplicate values (each grid value once)"
    if collaborators:
        if len(collaborators) > MAX_COLLABORATORS:
            return (f"collaborators has {len(collaborators)} values: at most {MAX_COLLABORATORS} (the bound "
                    "hydra_env.bench.sweep.MAX_COLLABORATORS)")
        for v in collaborators:
            if not (is_model_name(v) or is_plugin_model(v)):
                return (f"collaborators = {_show(v)}: each value must be a zoo model name or 'plugin:NAME' (a detector "
                        "plug-in)")
        if not set(presets) & set(COLLABORATOR_PRESETS):
            return (f"collaborators = {_show(list(collaborators))}: they replace the collaborators of the presets "
                    f"{list(COLLABORATOR_PRESETS)}; add one of them to presets")
    return None


def check_grid(presets: Sequence[str], policies: Sequence[str], noises: Sequence[Any], worlds: Any, seeds: Any,
               frames: Sequence[Any], max_collaborators: Any, first_world: Any, churn: Sequence[Any] = (),
               links: Sequence[Any] = (), fusion: Sequence[Any] = (), collaborators: Sequence[Any] = ()) -> None:
    """``ValueError`` (``KEY = VALUE: rule``, naming the bound) unless every size of a grid is within
    its bound: each list at most :data:`MAX_AXIS_VALUES` values, the integers of :func:`bound_error`,
    and at most :data:`MAX_JOBS` jobs; and the plug-in axes are valid names (:func:`plugin_axes_error`).
    Only sizes and names are read: call it before building anything."""
    for key, values in (("presets", presets), ("policies", policies), ("noises", noises), ("frames", frames),
                        ("churn", churn), ("links", links), ("fusion", fusion)):
        if len(values) > MAX_AXIS_VALUES:
            raise ValueError(f"{key} has {len(values)} values: at most {MAX_AXIS_VALUES} (the bound "
                             "hydra_env.bench.sweep.MAX_AXIS_VALUES)")
    for key, value in (("worlds", worlds), ("seeds", seeds), ("max_collaborators", max_collaborators),
                       ("first_world", first_world), *(("frames", f) for f in frames)):
        error = bound_error(key, value)
        if error is not None:
            raise ValueError(f"{key} = {_show(value)}: {error}")
    error = plugin_axes_error(presets, fusion, collaborators)
    if error is not None:
        raise ValueError(error)
    jobs = grid_jobs(presets, noises, worlds, seeds, frames, max_collaborators, churn, links, fusion)
    if jobs > MAX_JOBS:
        raise ValueError(f"presets x noises x worlds x seeds x frames = {jobs} jobs (worlds = {worlds}, seeds = "
                         f"{seeds}): at most {MAX_JOBS} (the bound hydra_env.bench.sweep.MAX_JOBS); split the sweep")


@dataclass(frozen=True)
class ChurnSetting:
    """One churn setting of the grid: a name (the tables' tag ``churn=NAME``) and the ``ChurnConfig``
    fields it changes from the ``churn`` preset's."""

    name: str
    changes: tuple[tuple[str, Any], ...] = ()

    def config(self, noise: float) -> Any:
        """The ``ChurnConfig`` of this setting at pose noise ``noise``."""
        from hydra_env.config import AgentSpec, make_config

        values = {k: tuple(AgentSpec(m) for m in v) if k in ("mix", "initial") else v for k, v in self.changes}
        return replace(make_config("churn", noise).churn, **values)


@dataclass(frozen=True)
class LinkSetting:
    """One link setting of the grid: a name (the tables' tag ``link=NAME``) and the ``LinkConfig``
    fields it sets (:data:`LINK_FIELDS`)."""

    name: str
    changes: tuple[tuple[str, Any], ...] = ()

    def config(self) -> Any:
        """The ``LinkConfig`` of this setting."""
        from hydra_env.comm.link import LinkConfig

        return LinkConfig(**dict(self.changes))

    def overrides(self) -> tuple[tuple[str, Any], ...]:
        """The ``EnvConfig`` fields a job of this setting plays under: the link, the codec routes
        (:data:`LINK_CODECS`) and each route's size in the observations."""
        return (("link", self.config()), ("feature_codecs", LINK_CODECS), ("observe_route_bytes", True))


@dataclass(frozen=True)
class Sweep:
    """A benchmark grid (a shipped experiment or a user's sweep file); each field overridable from the
    command line."""

    name: str
    presets: tuple[str, ...]
    policies: tuple[str, ...]
    noises: tuple[float, ...]
    worlds: int  # world seeds (dataset seeds first_world + w)
    seeds: int  # episodes (sequences) per world
    frames: tuple[int, ...]
    description: str = ""
    first_world: int = BENCH_DATA_SEED
    max_collaborators: int = 8
    churn: tuple[ChurnSetting, ...] = ()
    links: tuple[LinkSetting, ...] = ()
    fusion: tuple[str, ...] = ()
    """The ego's stage-1 fusion operators, a grid axis (tag ``fusion=NAME``): :data:`FUSION_DEFAULT` or a
    plug-in's name (``EnvConfig.fusion_operator``); ``()`` (default): the ego model's own, untagged."""
    collaborators: tuple[str, ...] = ()
    """The collaborators of every ``arch`` / ``latent`` episode, in join order (zoo names or
    ``"plugin:NAME"``; tag ``kinds=...``); ``()`` (default): the presets' own."""
    allow_modules: tuple[str, ...] = ()
    """Modules whose ``module:Class`` policies may be imported: the caller's (``--allow-module``,
    ``load_sweep(path, allow_modules=...)``), never the file's."""


_DEFAULTS: dict[str, Any] = {"worlds": 5, "seeds": 1, "frames": (20,)}
_REQUIRED = ("presets", "policies", "noises")
_KEYS = tuple(f.name for f in fields(Sweep) if f.name != "allow_modules")
"""The keys a sweep file may set (every :class:`Sweep` field but ``allow_modules``)."""


class _Checker:
    """Validation of one file's values; every failure a one-line :class:`SweepError`."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, key: str, value: Any, allowed: str) -> SweepError:
        return SweepError(f"{self.source}: {key} = {_show(value)}: {allowed}")

    def strings(self, key: str, value: Any, choices: tuple[str, ...] | None = None) -> tuple[str, ...]:
        def each(v: Any) -> str:
            if not isinstance(v, str) or not v.strip():
                raise self.fail(key, v, "each value must be a non-empty string")
            if choices is not None and v not in choices:
                raise self.fail(key, v, f"unknown; allowed: {', '.join(choices)}")
            return v

        return tuple(self.items(key, value, each))

    def items(self, key: str, value: Any, each: Callable[[Any], Any]) -> list[Any]:
        """``each(v)`` of every value of list ``value``: a list of 1 to :data:`MAX_AXIS_VALUES` values,
        each checked by ``each`` (which raises) before any two are compared, none twice."""
        if not isinstance(value, list):
            raise self.fail(key, value, "must be a list")
        if not value:
            raise SweepError(f"{self.source}: {key} is empty: the grid would have no jobs; give at least one value")
        if len(value) > MAX_AXIS_VALUES:
            raise SweepError(f"{self.source}: {key} has {len(value)} values: at most {MAX_AXIS_VALUES} (the bound "
                             "hydra_env.bench.sweep.MAX_AXIS_VALUES)")
        out = [each(v) for v in value]
        dupes = sorted({_show(v) if isinstance(v, dict) else str(v) for v in value if value.count(v) > 1})
        if dupes:
            raise self.fail(key, value, f"duplicate values {dupes} (each grid value once)")
        return out

    def integer(self, key: str, value: Any) -> int:
        error = bound_error(key, value)
        if error is not None:
            raise self.fail(key, value, error)
        return int(value)

    def noise(self, value: Any) -> float:
        from hydra_env.config import MAX_POS_STD

        number = _number(value)
        if number is None or not 0 <= number <= MAX_POS_STD:
            raise self.fail("noises", value, f"a pose noise must be a number in [0, {MAX_POS_STD:g}] (sigma, "
                            "metres and degrees)")
        return number

    def churn_value(self, key: str, value: Any) -> Any:
        """A churn field's value, its type checked (its range is ``ChurnConfig``'s to check)."""
        if key == "name":
            return value
        if key in ("mix", "initial"):
            return self.strings(f"churn.{key}", value)
        if key == "mean_lifetime" and value == "none":
            return None
        if key == "leave_out_of_range":
            if not isinstance(value, bool):
                raise self.fail(f"churn.{key}", value, "must be true or false")
            return value
        if _number(value) is None:
            raise self.fail(f"churn.{key}", value, "must be a finite number (not a bool or a string)"
                            + ("; or \"none\"" if key == "mean_lifetime" else ""))
        return value

    def link_value(self, key: str, value: Any) -> Any:
        """A link field's value, its type checked (its range is ``LinkConfig``'s to check)."""
        if key == "name":
            return value
        if key == "async_mode" and not isinstance(value, str):
            raise self.fail(f"links.{key}", value, "must be a string ('sim' or 'real')")
        if key == "receive_budget_bytes" and not is_int(value):
            raise self.fail(f"links.{key}", value, "must be an integer (bytes)")
        if key not in ("async_mode", "receive_budget_bytes") and _number(value) is None:
            raise self.fail(f"links.{key}", value, "must be a finite number (not a bool or a string)")
        return value

    def settings(self, key: str, value: Any, fields: tuple[str, ...], read: Callable[[str, Any], Any],
                 make: Callable[[str, tuple[tuple[str, Any], ...]], Any], built: Callable[[Any], Any]) -> tuple:
        """The ``[[key]]`` tables of named grid settings (churn, links): each a table with a unique
        non-empty ``name`` and keys of ``fields``, each value through ``read``, each setting
        ``make(name, changes)`` checked by building it (``built``); one-line errors naming the key."""
        what = "churn" if key == "churn" else "link"

        def table(t: Any) -> dict[str, Any]:
            if not isinstance(t, dict):
                raise self.fail(key, t, f"each {what} setting must be a table ([[{key}]])")
            unknown = sorted(set(t) - {"name", *fields})
            if unknown:
                raise self.fail(f"{key}.{unknown[0]}", t[unknown[0]], f"unknown key; allowed: name, {', '.join(fields)}")
            name = t.get("name")
            if not isinstance(name, str) or not name.strip():
                raise self.fail(f"{key}.name", name, f"each {what} setting needs a non-empty string name")
            return {k: read(k, v) for k, v in t.items()}

        out = []
        for t in self.items(key, value, table):
            setting = make(t["name"], tuple((k, t[k]) for k in fields if k in t))
            try:
                built(setting)
            except (ValueError, TypeError, OverflowError) as exc:
                raise SweepError(f"{self.source}: {what} setting {t['name']!r}: {exc}".replace("\n", " ")) from None
            out.append(setting)
        names = [s.name for s in out]
        if len(set(names)) < len(names):
            raise self.fail(f"{key}.name", names, f"{what} setting names must be unique")
        return tuple(out)

    def collaborators(self, value: Any) -> tuple[str, ...]:
        """The ``collaborators`` list's types: non-empty strings, a kind may repeat (two agents of one kind)."""
        if not isinstance(value, list) or not value:
            raise self.fail("collaborators", value, "must be a non-empty list of zoo model names or 'plugin:NAME'")
        for v in value:  # their count and names: plugin_axes_error, through check_grid
            if not isinstance(v, str) or not v.strip():
                raise self.fail("collaborators", v, "each value must be a non-empty string")
        return tuple(value)

    def links(self, value: Any) -> tuple[LinkSetting, ...]:
        """The ``[[links]]`` tables: values of :data:`LINK_FIELDS` typed strictly (``async_mode`` a
        string, ``receive_budget_bytes`` an int, the rest finite numbers), each a valid ``LinkConfig``."""
        return self.settings("links", value, LINK_FIELDS, self.link_value, LinkSetting, LinkSetting.config)

    def churn(self, value: Any, presets: tuple[str, ...]) -> tuple[ChurnSetting, ...]:
        """The ``[[churn]]`` tables (the ``churn`` preset's settings), each a valid ``ChurnConfig``."""
        if "churn" not in presets:
            raise self.fail("churn", value, "churn settings apply to the 'churn' preset: add it to presets")
        return self.settings("churn", value, CHURN_FIELDS, self.churn_value, ChurnSetting, lambda c: c.config(0.0))

def parse_sweep(data: Mapping[str, Any], source: str = "sweep", name: str = "sweep",
                allow_modules: Sequence[str] = ()) -> Sweep:
    """A :class:`Sweep` from a parsed TOML table (``source`` names it in errors; ``name`` is the
    default of its ``name`` key). ``allow_modules``: the modules the caller (never ``data``) allows
    ``module:Class`` policies from (:func:`~hydra_env.bench.policy_strings.parse_policy`)."""
    try:
        return _parse_sweep(data, source, name, tuple(allow_modules))
    except RecursionError:  # a Python caller's value nested deeper than the interpreter recurses
        raise SweepError(f"{source}: a value is nested too deeply (a sweep's values are scalars and lists of "
                         "them)") from None


def _parse_sweep(data: Mapping[str, Any], source: str, name: str, allow: tuple[str, ...]) -> Sweep:
    check = _Checker(source)
    if not isinstance(data, Mapping):
        raise SweepError(f"{source}: a sweep must be a table of keys; got {_show(data)}")
    if "allow_modules" in data:
        value = data["allow_modules"]
        modules = [m for m in value if isinstance(m, str) and all(part.isidentifier() for part in m.split("."))] \
            if isinstance(value, list) else []
        flags = " ".join(f"--allow-module {m}" for m in modules[:4]) or "--allow-module MODULE"
        raise check.fail("allow_modules", value, f"a sweep file cannot allow modules (running it would import "
                         f"code its author chose); pass {flags} on the command line instead")
    unknown = sorted(str(k) for k in set(data) - set(_KEYS))
    if unknown:
        raise SweepError(f"{source}: unknown key {_show(unknown[0])}; allowed: {', '.join(_KEYS)}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise SweepError(f"{source}: missing key {missing[0]!r} (required: {', '.join(_REQUIRED)})")
    values = {**_DEFAULTS, **data}
    for key in ("name", "description"):
        if key in values and not isinstance(values[key], str):
            raise check.fail(key, values[key], "must be a string")
    presets = check.strings("presets", values["presets"], SWEEP_PRESETS)
    policies = check.strings("policies", values["policies"])
    noises = tuple(check.items("noises", values["noises"], check.noise))
    frames_value = values["frames"]
    frames_list = list(frames_value) if isinstance(frames_value, (list, tuple)) else [frames_value]
    frames = tuple(check.items("frames", frames_list, lambda v: check.integer("frames", v)))
    worlds = check.integer("worlds", values["worlds"])
    seeds = check.integer("seeds", values["seeds"])
    first = check.integer("first_world", values.get("first_world", BENCH_DATA_SEED))
    max_collaborators = check.integer("max_collaborators", values.get("max_collaborators", 8))
    try:
        world_seeds(worlds, first)  # worlds <= MAX_WORLDS: a small tuple
    except ValueError as exc:
        raise SweepError(f"{source}: worlds = {worlds}, first_world = {first}: {exc}") from None
    churn = check.churn(values["churn"], presets) if "churn" in values else ()
    links = check.links(values["links"]) if "links" in values else ()
    fusion = check.strings("fusion", values["fusion"]) if "fusion" in values else ()
    collaborators = check.collaborators(values["collaborators"]) if "collaborators" in values else ()
    try:
        check_grid(presets, policies, noises, worlds, seeds, frames, max_collaborators, first, churn, links, fusion,
                   collaborators)
    except ValueError as exc:
        raise SweepError(f"{source}: {exc}") from None
    try:
        parse_policies(policies, allow)
    except ValueError as exc:
        raise SweepError(f"{source}: policies: {exc}".replace("\n", " ")) from None
    return Sweep(name=values.get("name", name), presets=presets, policies=policies, noises=noises, worlds=worlds,
                 seeds=seeds, frames=frames, description=values.get("description", ""), first_world=first,
                 max_collaborators=max_collaborators, churn=churn, links=links, fusion=fusion,
                 collaborators=collaborators, allow_modules=allow)


_STRUCTURE = re.compile(r"[\[\]{}=,.\n\"'#]")
_BASIC_STRING_BODY = re.compile(r'(?:[^"\\\n]|\\.)*')


def _multiline_end(text: str, start: int, quote: str) -> int:
    """Index after the ``quote * 3`` closing the multi-line string whose body starts at ``start``
    (up to two more quotes belong to the body); -1 if it is never closed."""
    i = start
    while True:
        j = text.find(quote * 3, i)
        if j < 0:
            return -1
        k = j
        while quote == '"' and k > start and text[k - 1] == "\\":
            k -= 1
        if (j - k) % 2:  # an escaped quote: not the closing one
            i = j + 1
            continue
        end = j + 3
        for _ in range(2):
            if text.startswith(quote, end):
                end += 1
        return end


def _toml_shape_error(text: str) -> str | None:
    """Why ``text`` nests deeper than a sweep may (arrays / inline tables beyond :data:`MAX_TOML_DEPTH`,
    keys of more than :data:`MAX_KEY_PARTS` dotted parts), naming the line and the key; read in one
    linear pass that skips strings and comments, before any TOML parser runs. None when it does not
    (text that is not valid TOML is left to the parser to report)."""
    stack: list[str] = []  # open arrays / inline tables of values
    at_key, header, parts = True, 0, 1  # in a key (or [table] header), its open brackets, its dotted parts
    key_start, key, table = 0, "", ""  # where the key being read starts; the last top-level key; the [table]

    def where(end: int) -> str:
        name = " ".join(text[key_start:end].split()) if (at_key or header) else key
        name = "".join(ch if ch.isprintable() else "?" for ch in name[:40]) + ("..." if len(name) > 40 else "")
        name = f"{table}.{name}" if table and not header else name
        return f"line {text.count(chr(10), 0, end) + 1}: {name or 'a value'}"

    i = 0
    while (m := _STRUCTURE.search(text, i)) is not None:
        c, i = m.group(), m.end()
        if c == "#":
            i = text.find("\n", i)
            if i < 0:
                return None
        elif c in "\"'":
            if text.startswith(c * 2, i):
                i = _multiline_end(text, i + 2, c)
            elif c == '"':
                i = _BASIC_STRING_BODY.match(text, i).end()
                i = i + 1 if text.startswith('"', i) else -1
            else:
                j, newline = text.find("'", i), text.find("\n", i)
                i = j + 1 if j >= 0 and not 0 <= newline < j else -1
            if i < 0:  # an unterminated string: not TOML
                return None
        elif c == "\n":
            if not stack:
                at_key, header, parts, key_start = True, 0, 1, i
        elif c == "." and (at_key or header):
            parts += 1
            if parts > MAX_KEY_PARTS:
                return (f"{where(i)}: a key of more than {MAX_KEY_PARTS} dotted parts (the bound "
                        "hydra_env.bench.sweep.MAX_KEY_PARTS; a sweep's keys are plain names)")
        elif header:
            header += {"[": 1, "]": -1}.get(c, 0)
            at_key = False
            if not header:
                table = " ".join(text[key_start:i].strip().strip("[]").split())[:40]
        elif c == "[" and at_key and not stack:  # a [table] or [[array of tables]] header
            header, parts = (2, 1) if text.startswith("[", i) else (1, 1)
            i += header - 1
        elif c in "[{":
            stack.append(c)
            if len(stack) > MAX_TOML_DEPTH:
                return (f"{where(i)}: arrays / inline tables nested more than {MAX_TOML_DEPTH} deep (the bound "
                        "hydra_env.bench.sweep.MAX_TOML_DEPTH)")
            at_key, parts, key_start = c == "{", 1, i
        elif c in "]}":
            if stack:
                stack.pop()
            at_key = False
        elif c == ",":
            if stack and stack[-1] == "{":
                at_key, parts, key_start = True, 1, i
        elif c == "=":
            if at_key and not stack:
                key = " ".join(text[key_start:i - 1].split())
            at_key = False
    return None


def load_sweep(path: str | Path, allow_modules: Sequence[str] = ()) -> Sweep:
    """The sweep of TOML file ``path`` (:class:`SweepError` for a missing, unparsable, oversized or
    invalid file); ``allow_modules`` as in :func:`parse_sweep` (the caller's, never the file's)."""
    path = Path(path)
    try:
        raw = read_regular_file(path, "the sweep file", MAX_SWEEP_BYTES,
                                "a sweep file (hydra_env.bench.sweep.MAX_SWEEP_BYTES)")
    except UnsafeFileError as exc:
        raise SweepError(f"{path}: {exc.what} {exc.problem}") from None
    except OSError as exc:
        raise SweepError(f"{path}: cannot read the sweep file ({exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SweepError(f"{path}: cannot read the sweep file ({exc})") from None
    problem = _toml_shape_error(text)
    if problem is not None:
        raise SweepError(f"{path}: {problem}")
    try:
        data = tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError; a 4300-digit integer is a plain ValueError
        raise SweepError(f"{path}: not valid TOML ({exc})".replace("\n", " ")) from None
    return parse_sweep(data, str(path), path.stem, allow_modules)
