"""The project's packages import each other in one direction only: common <- model <- pipeline <- train, sim_eval
(docs/design_notes.md, "one CLI library"), with plain imports, never `importlib` by name across packages."""

from __future__ import annotations

import ast
from pathlib import Path

from test_train_support import REPO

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
