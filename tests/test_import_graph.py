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
