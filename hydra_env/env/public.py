"""What a policy may see of the env's infos: everything but each agent's privileged ``truth``."""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

__all__ = ["public_infos"]


def public_infos(infos: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``infos`` without the privileged ``truth`` of each agent (what a policy may see), as a deep
    copy: a policy that modifies what it is shown cannot change the caller's infos (the runner
    scores from them)."""
    return {a: {k: copy.deepcopy(v) for k, v in i.items() if k != "truth"} for a, i in infos.items()}
