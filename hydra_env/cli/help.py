"""Help formatting and argument types shared by the ``hydra-env`` commands (and ``policies.train_router``)."""

from __future__ import annotations

import argparse
import re

_RST_ROLE = re.compile(r":[\w.:-]+:`(~?)([^`]*)`")
_RST_QUOTE = re.compile(r"``([^`]*)``|`([^`]*)`")


def strip_rst(text: str) -> str:
    """``text`` with its RST markup (double-backtick literals, roles such as :class:, single backticks)
    reduced to the plain words, since a terminal shows the markup raw."""
    text = _RST_ROLE.sub(lambda m: m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2), text)
    return _RST_QUOTE.sub(lambda m: m.group(1) if m.group(1) is not None else m.group(2), text)


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Help that ends every option taking a value with ``(default: ...)``, unless its help already
    says its default or it has none to show (None, an empty list, a plain on/off switch)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not _shows_default(action) or "%(default)" in text or "(default" in text:
            return text
        return text + " (default: %(default)s)"


def _shows_default(action: argparse.Action) -> bool:
    """Whether ``action``'s default is worth printing: an option with a value (or a --x/--no-x switch) and a default."""
    if not action.option_strings or action.default in (None, argparse.SUPPRESS) or action.default == []:
        return False
    return action.nargs != 0 or isinstance(action, argparse.BooleanOptionalAction)


def flag_text(value: object, sep: str) -> str:
    """``value`` spelt as it is typed on the command line (tuples joined by ``sep``, floats short)."""
    if isinstance(value, tuple):
        return sep.join(flag_text(v, sep) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _command(sub: argparse._SubParsersAction, name: str, **kwargs: str) -> argparse.ArgumentParser:
    """Add subcommand ``name``, with the top parser's formatter (argparse does not pass it down)."""
    return sub.add_parser(name, formatter_class=DefaultsHelpFormatter, **kwargs)


# The argument types keep their names: argparse prints a type's name in its "invalid ... value" errors.


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {value}")
    return value


def _non_negative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {value}")
    return value


def _non_negative_float(text: str) -> float:
    value = float(text)
    if not value >= 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; got {text}")
    return value


def _domains(text: str) -> tuple[str, ...]:
    from hydra_env.world.domains import DOMAINS

    names = tuple(d.strip() for d in text.split(",") if d.strip())
    unknown = [d for d in names if d not in DOMAINS]
    if not names or unknown:
        raise argparse.ArgumentTypeError(f"unknown domain(s) {unknown or text!r}; valid: {sorted(DOMAINS)}")
    return names


def _device(text: str) -> str:
    """``--device``: cpu, cuda or cuda:N (:func:`hydra_env.core.names.is_device_name`)."""
    from hydra_env.core.names import is_device_name

    if not is_device_name(text):
        raise argparse.ArgumentTypeError(f"--device must be cpu, cuda or cuda:N; got {text!r}")
    return text
