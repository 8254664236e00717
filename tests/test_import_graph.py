"""The project's packages import each other in one direction only: common <- model <- pipeline <- train, sim_eval
(docs/design_notes.md, "one CLI library"), with plain imports, never `importlib` by name across packages."""

from __future__ import annotations

import ast
from pathlib import Path

from conftest import REPO

PACKAGES = ("common", "model", "pipeline", "train", "sim_eval")
ALLOWED = {
    "common": set(),
    "model": {"common"},
    "pipeline": {"common", "model"},
    "train": {"common", "model", "pipeline"},
    "sim_eval": {"common", "model", "pipeline"},
}


def edges(package: str) -> dict[str, list[str]]:
    """{imported project package: [files]} of the imports (top-level and in functions) of `package`."""
    out: dict[str, list[str]] = {}
    for path in sorted((REPO / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            elif (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", None) == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
            ):
                names = [f"importlib:{node.args[0].value}"]
            for name in names:
                out.setdefault(name, []).append(str(path.relative_to(REPO)))
    return out


def test_packages_import_downwards_only_and_never_through_importlib():
    for package in PACKAGES:
        found = edges(package)
        for name, files in found.items():
            assert not name.startswith("importlib:"), f"{files}: importlib.import_module({name[10:]!r})"
            top = name.split(".")[0]
            if top in PACKAGES and top != package:
                assert top in ALLOWED[package], f"{package} -> {top} in {sorted(set(files))}"


def test_the_check_sees_a_forbidden_edge(tmp_path, monkeypatch):
    """The walker finds imports inside functions (where the lazy ones live)."""
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "x.py").write_text("def f():\n    from pipeline.cache import open_cache\n")
    monkeypatch.setattr(__import__(__name__), "REPO", Path(tmp_path))
    assert "pipeline.cache" in edges("model")


# Every other folder of the repository and what it may import (the packages above keep their own rule: none
# of them imports these folders, except train's export of a LeRobot policy through the plugin).
PLUGIN = "lerobot_policy_gwm_vla"  # plugins/lerobot_policy_gwm_vla: the LeRobot policy plugin's package
FOLDER_RULES = {
    "plugins": {"common", "model", "pipeline"},  # a LeRobot policy: the model and its batch contract
    "scripts": {*PACKAGES, "scripts"},  # entry points over every stage
    # benchmarks drive every stage and the main job, and write their inputs with the tests' fixture writers
    "benchmarks": {*PACKAGES, "scripts", "benchmarks", "test fixtures"},
    "tests": None,  # the tests may import anything
}
PACKAGE_EXTRA = {"train": {"plugins"}}  # train/export.py writes a LeRobot policy with the plugin's export


def folder_of(name: str) -> str | None:
    """The repository folder an imported module name lives in (None: a third-party or standard module)."""
    top = name.split(".")[0]
    if top in PACKAGES:
        return top
    if top == PLUGIN:
        return "plugins"
    for folder in ("scripts", "benchmarks"):
        if top == folder or (REPO / folder / f"{top}.py").exists():
            return folder
    if top == "conftest" or top.startswith("test_"):
        return "tests"
    if (REPO / "tests" / f"{top}.py").exists():
        return "test fixtures"
    return None


def folder_edges(folder: str) -> dict[str, list[str]]:
    """{folder imported: ["file: module", ...]} of the imports of the folder's files."""
    out: dict[str, list[str]] = {}
    for name, files in edges(folder).items():
        target = folder_of(name.removeprefix("importlib:"))
        if target is not None and target != folder:
            out.setdefault(target, []).extend(f"{f}: {name}" for f in files)
    return out


def test_every_folder_imports_only_what_its_rule_allows():
    with_code = {
        d.name
        for d in REPO.iterdir()
        if d.is_dir() and not d.name.startswith(".") and next(d.rglob("*.py"), None)
    }
    assert with_code <= set(PACKAGES) | set(FOLDER_RULES), f"folders without an import rule: {with_code}"
    for package in PACKAGES:
        for target, where in folder_edges(package).items():
            allowed = ALLOWED[package] | PACKAGE_EXTRA.get(package, set())
            assert target in allowed, f"{package} -> {target}: {sorted(set(where))}"
    for folder, allowed in FOLDER_RULES.items():
        if allowed is None:
            continue
        for target, where in folder_edges(folder).items():
            assert target in allowed, f"{folder} -> {target}: {sorted(set(where))}"


def test_the_folder_check_sees_a_forbidden_edge(tmp_path, monkeypatch):
    """A script importing a benchmark module and the plugin importing train are both found."""
    (tmp_path / "scripts").mkdir()
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "harness.py").write_text("")
    (tmp_path / "scripts" / "x.py").write_text("def f():\n    import harness\n")
    (tmp_path / "plugins").mkdir()
    (tmp_path / "plugins" / "p.py").write_text("from train.export import main\n")
    monkeypatch.setattr(__import__(__name__), "REPO", Path(tmp_path))
    assert "benchmarks" in folder_edges("scripts") and "benchmarks" not in FOLDER_RULES["scripts"]
    assert "train" in folder_edges("plugins") and "train" not in FOLDER_RULES["plugins"]


def module_imports(package: str) -> dict[str, set[str]]:
    """{module: the modules of `package` it imports} for every file under `package`: module-level imports,
    imports inside functions and under `if TYPE_CHECKING:` alike (ast.walk), relative imports resolved;
    `from package import name` is an import of the submodule `package.name` where that file exists, else of
    the package's `__init__`."""
    root = REPO / package
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        found: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".")[: len(name.split(".")) - node.level + (1 if is_package else 0)]
                    base = ".".join([*anchor, *([base] if base else [])])
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            found.update(t for t in targets if t in modules and t != name)
        graph[name] = found
    return graph


def import_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of `graph` as [a, b, ..., a], or None (depth-first search, modules in sorted order)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_no_import_cycle_inside_pipeline():
    cycle = import_cycle(module_imports("pipeline"))
    assert cycle is None, f"import cycle in pipeline/: {' -> '.join(cycle)}"


def test_the_cycle_check_sees_a_cycle_through_a_function_level_import(tmp_path, monkeypatch):
    (tmp_path / "pipeline" / "sub").mkdir(parents=True)
    (tmp_path / "pipeline" / "__init__.py").write_text("")
    (tmp_path / "pipeline" / "sub" / "__init__.py").write_text("")
    (tmp_path / "pipeline" / "a.py").write_text("from pipeline.sub import b\n")
    (tmp_path / "pipeline" / "sub" / "b.py").write_text("def f():\n    from ..a import x\n")
    monkeypatch.setattr(__import__(__name__), "REPO", Path(tmp_path))
    graph = module_imports("pipeline")
    assert graph["pipeline.a"] == {"pipeline.sub.b"}
    assert import_cycle(graph) == ["pipeline.a", "pipeline.sub.b", "pipeline.a"]
    (tmp_path / "pipeline" / "sub" / "b.py").write_text("x = 1\n")
    assert import_cycle(module_imports("pipeline")) is None


def test_the_contract_module_imports_only_the_standard_library():
    """common/contract.py is imported by every stage, the plugin and the scripts: no project module, no
    third-party package (importing the contract never loads torch)."""
    import sys

    tree = ast.parse((REPO / "common" / "contract.py").read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "." for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    outside = [n for n in names if n.split(".")[0] not in sys.stdlib_module_names | {"__future__"}]
    assert names and not outside, f"common/contract.py imports {outside}"
