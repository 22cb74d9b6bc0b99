"""``hydra-env export`` and ``hydra-env train --data``: recorded layouts through the command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pypcd4")
pytest.importorskip("yaml")

from hydra_env.cli import main  # noqa: E402
from hydra_env.data import DatasetConfig  # noqa: E402
from hydra_env.data.formats import open_dataset  # noqa: E402
from hydra_env.data.synthetic import SyntheticDataset  # noqa: E402


def _export(tmp: Path, *args: str) -> int:
    return main(["export", "--quiet", "--seed", "5", "--sequences", "2", "--frames", "3", *args])


def test_export_opv2v_writes_the_generated_world_in_the_layout(tmp_path: Path) -> None:
    assert _export(tmp_path, "--format", "opv2v", "--split", "validate", "--out", str(tmp_path / "o")) == 0
    src = open_dataset(tmp_path / "o", "opv2v", "validate", domains=("d0",))
    ref = SyntheticDataset(DatasetConfig(seed=5, num_sequences=2, num_frames=3, domains=("d0",)))
    assert (src.num_sequences, src.num_frames) == (2, 3)
    for s in range(2):
        a, b = src.frame(s, 2), ref.frame(s, 2)
        order = np.argsort(a.object_ids), np.argsort(b.object_ids)
        np.testing.assert_allclose(a.object_boxes[order[0]], b.object_boxes[order[1]], atol=1e-6)
        np.testing.assert_array_equal(a.scan(0, "d0").points, b.scan(0, "d0").points)
    # an export is replaced only on request
    assert _export(tmp_path, "--format", "opv2v", "--out", str(tmp_path / "o")) == 2


def test_export_dair_generates_junctions_with_a_roadside_unit(tmp_path: Path) -> None:
    assert _export(tmp_path, "--format", "dair", "--out", str(tmp_path / "d")) == 0
    src = open_dataset(tmp_path / "d", "dair")
    assert src.num_sequences == 2 and src.frame(0, 0).num_agents == 2
    assert set(src.frame(0, 0).agent_types) == {"cav", "rsu"}


def test_train_data_trains_and_saves_a_zoo_model_from_an_exported_copy(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert _export(tmp_path, "--format", "opv2v", "--split", "train", "--out", str(tmp_path / "tr")) == 0
    assert main(["export", "--quiet", "--seed", "6", "--sequences", "1", "--frames", "3", "--format", "opv2v",
                 "--split", "validate", "--out", str(tmp_path / "va")]) == 0
    zoo_dir = tmp_path / "zoo"
    zoo_dir.mkdir()
    code = main(["train", "--data", str(tmp_path / "tr"), "--val-data", str(tmp_path / "va"), "--steps", "2",
                 "--batch-size", "1", "--name", "pp-d0-s21", "--seed", "21", "--out-dir", str(tmp_path / "runs"),
                 "--save-to-zoo", "--zoo-dir", str(zoo_dir), "--quiet"])
    assert code == 0, capsys.readouterr().err
    card = json.loads((zoo_dir / "pp-d0-s21.json").read_text())
    assert f"--data {tmp_path / 'tr'} --format opv2v --split train" in card["training_command"]
    extra = json.loads((tmp_path / "runs" / "pp-d0-s21" / "config.json").read_text())["extra"]
    assert extra == {"data": str((tmp_path / "tr").resolve()), "format": "opv2v", "split": "train"}
    from hydra_env.perception import zoo

    assert zoo.load("pp-d0-s21", zoo_dir).info.name == "pp-d0-s21"
    # its fusion net on the dataset's frames (detector frozen): the model can then be the env's ego
    code = main(["train", "--collaborative", "--collab-steps", "0", "--fusion-steps", "2", "--fusion-val-groups", "2",
                 "--data", str(tmp_path / "tr"), "--val-data", str(tmp_path / "va"), "--name", "pp-d0-s21",
                 "--seed", "21", "--out-dir", str(tmp_path / "runs"), "--zoo-dir", str(zoo_dir), "--quiet"])
    assert code == 0, capsys.readouterr().err
    card = json.loads((zoo_dir / "pp-d0-s21.json").read_text())
    assert card["collaborative"]["steps_done"] == 2 and "--data" in card["collaborative"]["training_command"]
    import hydra_env
    from hydra_env.config import AgentSpec, ChurnConfig

    source = open_dataset(tmp_path / "va", "opv2v", "validate")
    env = hydra_env.parallel_env("latent", source=source, dataset=source.config, zoo_dir=str(zoo_dir),
                                 ego_model="pp-d0-s21", churn=ChurnConfig(initial=(AgentSpec("pp-d0-s21"),)))
    env.reset(seed=0)
    _, rewards, *_ = env.step({a: np.array([0, 0]) if a == "ego" else 2 for a in env.agents})
    assert 0.0 <= rewards["ego"] <= 1.0 and len(env.last.routes) == 1


def test_train_data_errors_name_the_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--data", str(tmp_path / "missing"), "--steps", "1", "--quiet",
                 "--out-dir", str(tmp_path / "runs")]) == 2
    assert "missing" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--collaborative", "--quiet"]) == 2
    assert "add --collab-steps 0" in capsys.readouterr().err


@pytest.mark.slow  # 13-66 s on 2 cores (the default run stays near its budget): pytest -m slow
def test_bench_data_on_an_exported_copy_gives_the_generated_worlds_tables(tmp_path: Path) -> None:
    """The fusion experiment (ego + k H_P, every agent on the d0 sensor) played on an OPV2V export of
    bench world 4242 gives byte-identical AP tables to the same experiment on the generated world."""
    assert main(["export", "--quiet", "--seed", "4242", "--sequences", "2", "--frames", "3", "--format", "opv2v",
                 "--max-cav", "0", "--out", str(tmp_path / "w")]) == 0
    common = ["bench", "--experiment", "fusion", "--noise", "0", "--frames", "3", "--workers", "1", "--bootstrap",
              "50", "--quiet"]
    assert main([*common, "--seeds", "2", "--worlds", "1", "--out", str(tmp_path / "gen")]) == 0
    assert main([*common, "--data", str(tmp_path / "w"), "--out", str(tmp_path / "rec")]) == 0
    generated = (tmp_path / "gen" / "results.csv").read_text()
    assert generated == (tmp_path / "rec" / "results.csv").read_text()
    assert len(generated.splitlines()) > 100
    summary = json.loads((tmp_path / "rec" / "results.json").read_text())
    assert summary["data"] == [[str((tmp_path / "w").resolve()), "opv2v", "test"]]
    assert "sequence(s) of the recorded opv2v dataset" in (tmp_path / "rec" / "report.md").read_text()


def test_bench_data_errors_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _export(tmp_path, "--format", "opv2v", "--out", str(tmp_path / "w")) == 0
    assert main(["bench", "--data", str(tmp_path / "w"), "--seeds", "5", "--quiet", "--out", str(tmp_path / "o")]) == 2
    assert "--seeds 5: the opv2v dataset" in capsys.readouterr().err
    assert main(["bench", "--experiment", "scalability", "--data", str(tmp_path / "w"), "--quiet",
                 "--out", str(tmp_path / "o")]) == 2
    assert "generate their own scenes" in capsys.readouterr().err
    assert main(["bench", "--data", str(tmp_path / "nowhere"), "--quiet", "--out", str(tmp_path / "o")]) == 2
    assert "nowhere" in capsys.readouterr().err
