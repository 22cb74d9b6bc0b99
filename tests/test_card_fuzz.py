"""Fuzzing zoo and aligner cards (issue 28): any edit of a card, re-signed so that its hashes agree,
and any damage to its bytes, gives either a model built as the card says or a one-line ZooError
naming the card's file; never another exception, a hang or a giant allocation."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from conftest import copy_zoo, set_path, tree_paths
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from hydra_env.perception import aligner_zoo, zoo

EGO, SENDER, ALIGNER = "pp-d0-s0", "voxelnet-d0-s4", "heal-voxelnet-d0-s4"

HOSTILE = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.sampled_from([10**30, 2**63, -1, 0, 10**7, 2_000_000, 1e308, -1e308, 1e-300]),
    st.floats(allow_nan=False, allow_infinity=False, width=64),
    st.text(max_size=12), st.lists(st.integers(-3, 10**7), max_size=5),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=3),
)
"""Values a hostile card may hold where a number, string, list or object is expected (JSON-writable:
no NaN or inf, which ``json.dumps`` would write as non-JSON)."""


@pytest.fixture(scope="module")
def zoo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A private zoo: the shipped ego (collaborative), the VoxelNet sender and its HEAL aligner."""
    return copy_zoo(tmp_path_factory.mktemp("fuzz-zoo"), (EGO, SENDER), (ALIGNER,))


def _check_outcome(call: Any, path: Path) -> Any:
    """``call()``'s result, or None after checking that it raised a one-line ZooError naming ``path``
    (a card) or the weights beside it (a card whose valid options build a model its weights do not fit)."""
    try:
        return call()
    except zoo.ZooError as exc:
        text = str(exc)
        named = str(path) in text or str(path.with_suffix(".safetensors")) in text  # the card or its weights
        assert "\n" not in text and named and len(text) < 1000, text
        return None


EGO_PATHS = tree_paths(json.loads((zoo.ZOO_DIR / f"{EGO}.json").read_text()))
ALIGNER_PATHS = tree_paths(json.loads((zoo.ZOO_DIR / "aligners" / f"{ALIGNER}.json").read_text()))
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@FUZZ
@given(path=st.sampled_from([p for p in EGO_PATHS if p[-1] not in ("sha256",)]), value=HOSTILE)
def test_a_resigned_ego_card_builds_as_it_says_or_is_refused(zoo_root: Path, path: tuple, value: Any) -> None:
    card_path = zoo_root / f"{EGO}.json"
    original = (zoo.ZOO_DIR / f"{EGO}.json").read_text()
    raw = json.loads(original)
    set_path(raw, path, value)
    raw["sha256"] = zoo.card_sha256(raw)
    card_path.write_text(json.dumps(raw))
    try:
        model = _check_outcome(lambda: zoo.load_collaborative(EGO, zoo_root), card_path)
        if model is not None:  # accepted: the model is what the (edited) card says
            assert model.info == zoo.card(EGO, zoo_root).info
    finally:
        card_path.write_text(original)


SIZES = st.one_of(st.integers(-2, 2000), st.sampled_from([10**7, 2_000_000, 2**63, 10**30]), st.booleans(),
                  st.floats(allow_nan=False, allow_infinity=False))
FUSION_OPTIONS = st.fixed_dictionaries({}, optional={
    "channels": st.one_of(st.lists(SIZES, max_size=4), HOSTILE), "strides": st.one_of(st.lists(SIZES, max_size=4), HOSTILE),
    "blocks": st.one_of(st.lists(SIZES, max_size=4), HOSTILE), "weighting": st.sampled_from(["sigmoid", "max", "x", 3]),
    "confidence_prior": HOSTILE, "residual": HOSTILE})
"""A card's ``fusion_options``: the sizes a fusion net is built with, hostile ones among them."""


@settings(FUZZ, deadline=10_000)
@given(options=FUSION_OPTIONS)
def test_fusion_options_build_what_they_say_quickly_or_are_refused(zoo_root: Path, options: dict) -> None:
    card_path = zoo_root / f"{EGO}.json"
    original = (zoo.ZOO_DIR / f"{EGO}.json").read_text()
    raw = json.loads(original)
    raw["collaborative"]["fusion_options"] = options
    raw["sha256"] = zoo.card_sha256(raw)
    card_path.write_text(json.dumps(raw))
    try:
        model = _check_outcome(lambda: zoo.load_collaborative(EGO, zoo_root), card_path)
        assert model is None or sum(p.numel() for p in model.fusion.parameters()) <= 2**24
    finally:
        card_path.write_text(original)


@settings(FUZZ, deadline=10_000)
@given(options=st.fixed_dictionaries({}, optional={"hidden": SIZES, "blocks": SIZES, "encoder": HOSTILE}))
def test_aligner_options_build_quickly_or_are_refused(zoo_root: Path, options: dict) -> None:
    card_path = zoo_root / "aligners" / f"{ALIGNER}.json"
    original = (zoo.ZOO_DIR / "aligners" / f"{ALIGNER}.json").read_text()
    raw = json.loads(original)
    raw["options"].update(options)
    raw["sha256"] = zoo.card_sha256(raw)
    card_path.write_text(json.dumps(raw))
    try:
        _check_outcome(lambda: aligner_zoo.load_aligner(ALIGNER, zoo_root), zoo_root / "aligners")
    finally:
        card_path.write_text(original)


@FUZZ
@given(path=st.sampled_from([p for p in ALIGNER_PATHS if p[-1] not in ("sha256",)]), value=HOSTILE)
@example(path=("sender",), value="")  # found by CI: the refusal named no file
def test_a_resigned_aligner_card_builds_as_it_says_or_is_refused(zoo_root: Path, path: tuple, value: Any) -> None:
    card_path = zoo_root / "aligners" / f"{ALIGNER}.json"
    original = (zoo.ZOO_DIR / "aligners" / f"{ALIGNER}.json").read_text()
    raw = json.loads(original)
    set_path(raw, path, value)
    raw["sha256"] = zoo.card_sha256(raw)
    card_path.write_text(json.dumps(raw))
    try:
        try:
            loaded = aligner_zoo.load_aligner(ALIGNER, zoo_root)
        except zoo.ZooError as exc:  # the aligner card, its weights or a model card it names
            text = str(exc)
            assert "\n" not in text and str(zoo_root) in text and len(text) < 1000, text
        else:
            assert loaded[0].options == raw["options"]
    finally:
        card_path.write_text(original)


@FUZZ
@given(data=st.data())
def test_damaged_card_bytes_are_refused_or_mean_the_same(zoo_root: Path, data: st.DataObject) -> None:
    card_path = zoo_root / f"{EGO}.json"
    original = (zoo.ZOO_DIR / f"{EGO}.json").read_bytes()
    damaged = bytearray(original)
    if data.draw(st.booleans(), label="truncate"):
        damaged = damaged[: data.draw(st.integers(0, len(original) - 1), label="length")]
    for _ in range(data.draw(st.integers(1, 4), label="flips")):
        if damaged:
            i = data.draw(st.integers(0, len(damaged) - 1), label="at")
            damaged[i] = data.draw(st.integers(0, 255), label="byte")
    card_path.write_bytes(bytes(damaged))
    try:
        card = _check_outcome(lambda: zoo.card(EGO, zoo_root), card_path)
        if card is not None:  # only a change that leaves the card's content as it was (white space, say)
            assert json.loads(bytes(damaged)) == json.loads(original)
    finally:
        card_path.write_bytes(original)
