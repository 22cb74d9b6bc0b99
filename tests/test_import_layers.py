"""Import layering: running a model imports no training code, importing ``Detections`` changes no
process setting, ``hydra_env``'s imports form no cycle between modules or between folders, and every
import runs down the layer order that ``docs/design.md`` states."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest
from conftest import ROOT, run_in_fresh_process, run_in_fresh_processes

PACKAGE = ROOT / "hydra_env"

TRAINING_ONLY = ("hydra_env.data.synthetic", "hydra_env.world", "hydra_env.metrics", "tqdm",
                 "hydra_env.training")
"""Module prefixes that only data generation and training need."""


def _code(statement: str, prefixes: tuple[str, ...]) -> str:
    """Code printing the modules starting with one of ``prefixes`` in ``sys.modules`` after ``statement``."""
    return (f"{statement}; import json; "
            f"print(json.dumps(sorted(m for m in sys.modules if m.startswith({prefixes!r}))))")


MODELS = ("hydra_env.perception.detector", "hydra_env.perception.collaborative", "hydra_env.perception.zoo")
LOAD_THE_ZOO = ("import torch; from hydra_env.perception import zoo; zoo.load_collaborative('pp-d0-s0'); "
                "[zoo.load(n) for n in zoo.available()]")
STATEMENTS = {"import torch": TRAINING_ONLY, **{f"import torch, {m}": TRAINING_ONLY for m in MODELS},
              LOAD_THE_ZOO: TRAINING_ONLY, "import hydra_env.env.parallel_env": ("hydra_env.training",)}


FORKED = """
import json, os, sys, traceback
import torch
def loaded(prefixes):
    return sorted(m for m in sys.modules if m.startswith(prefixes))
out = {"import torch": loaded(BASELINE)}
for statement, prefixes in RUNS:
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: this interpreter as it stood after `import torch`, nothing else run
        os.close(r)
        code = 1
        try:
            exec(statement, {})
            os.write(w, json.dumps(loaded(prefixes)).encode())
            code = 0
        except BaseException:
            traceback.print_exc()
        sys.stderr.flush()
        os._exit(code)
    os.close(w)
    with os.fdopen(r) as f:
        data = f.read()
    if os.waitpid(pid, 0)[1]:
        sys.exit(f"{statement!r} failed in its forked child")
    out[statement] = json.loads(data)
print(json.dumps(out))
"""
"""One fresh interpreter imports torch (the ``import torch`` baseline), then forks a child for each
other statement that starts with ``import torch``: each child is that interpreter as a fresh one would
stand after its own ``import torch``, so it loads what the statement's fresh interpreter would, for
one torch import instead of five."""


@pytest.fixture(scope="module")
def loaded() -> dict[str, list[str]]:
    """The modules of its prefixes in ``sys.modules`` after each of ``STATEMENTS`` in a fresh
    interpreter (hash salt 0): those starting with ``import torch`` in forked children of one
    interpreter that imported torch (``FORKED``), the others each in its own, all started together
    (each fresh interpreter imports torch, a few seconds apiece: six of them cost ~19-29 s before)."""
    forked = [(s, p) for s, p in STATEMENTS.items() if s.startswith("import torch") and s != "import torch"]
    alone = [(s, p) for s, p in STATEMENTS.items() if not s.startswith("import torch")]
    code = f"BASELINE = {STATEMENTS['import torch']!r}; RUNS = {forked!r}\n" + FORKED
    first, *rest = run_in_fresh_processes([(code, "0"), *[(_code(*it), "0") for it in alone]])
    out: dict[str, list[str]] = json.loads(first)
    for (statement, _), stdout in zip(alone, rest):
        out[statement] = json.loads(stdout)
    assert set(out) == set(STATEMENTS)
    return out


@pytest.fixture(scope="module")
def loaded_by_torch(loaded: dict[str, list[str]]) -> set[str]:
    """What ``import torch`` itself loads of those (``torch.hub`` imports tqdm)."""
    return set(loaded["import torch"])


@pytest.mark.parametrize("module", MODELS)
def test_importing_a_model_imports_no_data_generation_metrics_or_tqdm(module: str, loaded: dict[str, list[str]],
                                                                      loaded_by_torch: set[str]) -> None:
    assert set(loaded[f"import torch, {module}"]) == loaded_by_torch


def test_loading_the_zoo_models_imports_no_training_code(loaded: dict[str, list[str]],
                                                         loaded_by_torch: set[str]) -> None:
    assert set(loaded[LOAD_THE_ZOO]) == loaded_by_torch


def test_the_env_imports_no_training_code(loaded: dict[str, list[str]]) -> None:
    assert loaded["import hydra_env.env.parallel_env"] == []


def test_importing_detections_leaves_the_allocator_and_torch_alone() -> None:
    # a 16 MB malloc is served by mmap under glibc's defaults, from the heap once tuned (threshold 32 MB)
    code = ("import ctypes, hydra_env.core.detections, hydra_env.perception.types, hydra_env.runtime as r; "
            "libc = ctypes.CDLL(None); libc.malloc.restype = ctypes.c_void_p; before = r.heap_stats(); "
            "p = libc.malloc(16 * 2**20); after = r.heap_stats(); libc.free(ctypes.c_void_p(p)); "
            "mapped = None if before is None else after['mmapped'] - before['mmapped'] >= 16 * 2**20; "
            "print(json.dumps([r.allocator_tuned(), 'torch' in sys.modules, mapped]))")
    tuned, torch_loaded, mapped = json.loads(run_in_fresh_process("import json; " + code, "0"))
    assert not tuned and not torch_loaded
    assert mapped in (True, None)  # True: glibc's default threshold still applies; None: no mallinfo2


def test_tune_allocator_is_what_changes_the_threshold() -> None:
    code = ("import ctypes, json, hydra_env.runtime as r; tuned = r.tune_allocator(); "
            "libc = ctypes.CDLL(None); libc.malloc.restype = ctypes.c_void_p; before = r.heap_stats(); "
            "p = libc.malloc(16 * 2**20); after = r.heap_stats(); libc.free(ctypes.c_void_p(p)); "
            "print(json.dumps([tuned, None if before is None else after['mmapped'] - before['mmapped'] >= 16 * 2**20]))")
    tuned, mapped = json.loads(run_in_fresh_process(code, "0"))
    if not tuned or mapped is None:
        pytest.skip("needs glibc with mallopt and mallinfo2")
    assert mapped is False


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, name: str, modules: set[str], everywhere: bool) -> set[str]:
    """The ``hydra_env`` modules ``path`` imports: at module level (``if TYPE_CHECKING`` blocks left
    out), or ``everywhere`` (inside functions too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text())
    nodes: list[ast.AST] = list(ast.walk(tree)) if everywhere else []

    def module_level(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
                module_level(node.orelse)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                nodes.append(node)
            elif isinstance(node, (ast.If, ast.Try, ast.With)):
                for block in (node.body, getattr(node, "orelse", []), getattr(node, "finalbody", []),
                              *(h.body for h in getattr(node, "handlers", []))):
                    module_level(block)

    if not everywhere:
        module_level(tree.body)
    out: set[str] = set()
    for node in nodes:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            base, names = _named(node, package)
            out.update(names if base is None else [base, *names])
    return {m for m in out if m in modules}


def _named(node: ast.Import | ast.ImportFrom, package: str) -> tuple[str | None, list[str]]:
    """What an import statement in ``package`` names: ``from`` its resolved base module (None for a
    plain ``import``) and the dotted names (``base.name`` for each name of a ``from`` import)."""
    if isinstance(node, ast.Import):
        return None, [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        kept = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join([*kept, base] if base else kept)
    return base, [f"{base}.{a.name}" for a in node.names]


def _import_graph(everywhere: bool) -> dict[str, set[str]]:
    """Module -> the ``hydra_env`` modules (and their parent packages, which an import runs first) it
    imports; a module's own parent packages are left out (importing them is no cycle)."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    modules = set(paths)
    graph = {}
    for name, path in paths.items():
        edges = set()
        for target in _imports(path, name, modules, everywhere):
            parts = target.split(".")
            edges.update(".".join(parts[:i]) for i in range(1, len(parts) + 1))
        graph[name] = {t for t in edges & modules if t != name and not name.startswith(t + ".")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (as a path back to its start) per back edge of a depth-first walk."""
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def walk(node: str, stack: list[str]) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                walk(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            walk(node, [])
    return cycles


def test_hydra_env_module_level_imports_have_no_cycle() -> None:
    graph = _import_graph(everywhere=False)
    assert "hydra_env.perception.collaborative" in graph["hydra_env.perception.zoo"]
    assert _cycles(graph) == []


def test_no_cycle_even_through_imports_inside_functions() -> None:
    """The zoo <-> collaborative and storage <-> synthetic cycles went through function-level imports."""
    assert _cycles(_import_graph(everywhere=True)) == []


# -- folders and layers ----------------------------------------------------------------------------
DESIGN = ROOT / "docs" / "design.md"


def _unit_imports() -> dict[str, set[str]]:
    """Module -> the ``hydra_env`` modules it imports anywhere (functions and ``TYPE_CHECKING`` too),
    without the parent packages an import runs implicitly: ``from hydra_env import X`` counts as
    importing the package facade only when ``X`` is a name of it, not a submodule."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    out: dict[str, set[str]] = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                base, names = _named(node, package)
                targets.update(m for m in names if base is None or m in paths)
                if base is not None and not all(m in paths for m in names):
                    targets.add(base)  # a name of the module itself, not only its submodules
        out[name] = {t for t in targets if t in paths and t != name}
    return out


def _folder(module: str, packages: set[str]) -> str:
    """The package folder a module lives in (a package's ``__init__`` lives in its own folder)."""
    return module if module in packages else module.rpartition(".")[0]


def _unit(module: str) -> str:
    """The layer unit of a module: ``hydra_env`` (the facade), or ``hydra_env.X`` for a top-level
    module or subpackage ``X``."""
    return ".".join(module.split(".")[:2])


def test_no_cycle_between_folders() -> None:
    """Folder A imports folder B when a module of A imports one of B (anywhere): no cycle, at any depth
    (``perception`` <-> ``collab`` through the trainers was one that the module graph did not show)."""
    imports = _unit_imports()
    packages = {_module_name(p) for p in PACKAGE.rglob("__init__.py")}
    folders: dict[str, set[str]] = {f: set() for f in packages}
    for module, targets in imports.items():
        here = _folder(module, packages)
        for t in targets:
            there = _folder(t, packages)
            if there != here and not here.startswith(there + ".") and not there.startswith(here + "."):
                folders[here].add(there)
    assert _cycles(folders) == []


def _stated_layers() -> list[set[str]]:
    """The layer order of ``docs/design.md`` (the fenced block after ``<!-- layers -->``), bottom first:
    one row per layer, its units separated by ``|``."""
    text = DESIGN.read_text()
    block = re.search(r"<!-- layers -->\s*```text\n(.*?)```", text, re.S)
    assert block, "docs/design.md states the layer order in a ```text block after <!-- layers -->"
    rows = [line.split("#")[0].strip() for line in block.group(1).splitlines()]
    layers = [{f"hydra_env.{u.strip()}" if u.strip() != "hydra_env" else "hydra_env" for u in row.split("|")}
              for row in rows if row]
    return layers[::-1]  # the doc lists the top first


def _upward(imports: dict[str, set[str]], rank: dict[str, int]) -> list[tuple[str, str]]:
    """The imports of ``imports`` whose target's unit is not on a lower layer than the importer's."""
    return sorted((m, t) for m, targets in imports.items() for t in targets
                  if _unit(t) != _unit(m) and rank[_unit(t)] >= rank[_unit(m)])


def test_every_import_runs_down_the_layer_order_of_the_design_doc() -> None:
    rank = {u: i for i, row in enumerate(_stated_layers()) for u in row}
    imports = _unit_imports()
    units = {_unit(m) for m in imports}
    assert units == set(rank), (f"units missing from docs/design.md: {sorted(units - set(rank))}; "
                                f"listed but absent: {sorted(set(rank) - units)}")
    upward = _upward(imports, rank)
    assert upward == [], "imports that do not run down a layer: " + "; ".join(f"{m} -> {t}" for m, t in upward)


def test_the_layer_check_catches_upward_and_sideways_imports() -> None:
    rank = {u: i for i, row in enumerate(_stated_layers()) for u in row}
    assert rank["hydra_env.core"] < rank["hydra_env.geometry"] < rank["hydra_env.env"] < rank["hydra_env.training"]
    assert rank["hydra_env.training"] < rank["hydra_env.bench"] < rank["hydra_env.cli"]
    imports = {"hydra_env.core.classes": {"hydra_env.env.types"},  # up
               "hydra_env.perception.zoo": {"hydra_env.collab.late"},  # sideways: siblings on one layer
               "hydra_env.env.pipeline": {"hydra_env.core.classes", "hydra_env.env.messages"}}  # down, and within
    assert _upward(imports, rank) == [("hydra_env.core.classes", "hydra_env.env.types"),
                                      ("hydra_env.perception.zoo", "hydra_env.collab.late")]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
