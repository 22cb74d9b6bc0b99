"""A MessageCache shared by envs of the same frames (the bench's policies of one job): checked against each env."""

from __future__ import annotations

import pytest

from hydra_env.data import DatasetConfig
from hydra_env.env.factory import make_parallel_env

TINY = DatasetConfig(seed=3, num_sequences=1, num_frames=5, domains=("d0", "d1", "d2"))


def test_a_shared_message_cache_must_match_the_env() -> None:
    """Envs of the same frames may share one MessageCache (the bench's policies); one that would compute
    other values is refused, naming the field."""
    first = make_parallel_env("latent", dataset=TINY)
    second = make_parallel_env("arch", dataset=TINY, messages=first.messages)
    assert second.messages is first.messages and second.source is first.source
    with pytest.raises(ValueError, match="score_threshold"):
        make_parallel_env("latent", dataset=TINY, messages=first.messages, score_threshold=0.2)
    with pytest.raises(ValueError, match="another world"):
        make_parallel_env("latent", dataset=DatasetConfig(seed=4, num_sequences=1, num_frames=5), messages=first.messages)
