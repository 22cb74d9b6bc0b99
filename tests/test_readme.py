"""The README's two Quickstart commands stay first, and CI runs exactly the test command."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _quickstart_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S)][:2]


def test_readme_has_two_one_line_commands_at_top():
    commands = _quickstart_commands()
    assert len(commands) == 2
    assert all("\n" not in c for c in commands), "each Quickstart command must be one copy-paste line"
    main_job, tests = commands
    assert "pip install" in main_job and main_job.endswith("hydra-env bench")  # the benchmark is the main job
    assert "pip install" in tests and "pytest" in tests


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _quickstart_commands()[1] in ci


def test_readme_python_tour_runs():
    """The README's Python snippets run top to bottom in one namespace (a tour that works)."""
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 3
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, "README.md", "exec"), namespace)  # noqa: S102 - our own docs
    acc = namespace["acc"]
    assert acc.ap(0.5, "vehicle") == 1.0 and acc.ap(0.7, "vehicle") == 0.0
    assert namespace["frame"].object_boxes.shape[1] == 7
    assert tuple(namespace["F"].shape) == (64, 120, 120) and namespace["dets"].boxes.shape[1] == 7
