"""What a policy may see of the env's infos: everything but each agent's privileged ``truth``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["public_infos"]


def public_infos(infos: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``infos`` without the privileged ``truth`` of each agent (what a policy may see)."""
    return {a: {k: v for k, v in i.items() if k != "truth"} for a, i in infos.items()}
