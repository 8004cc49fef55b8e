"""The stages import one way (../shared/DESIGN.md, "Layout"): scans <- models <- index <- localisation
<- evaluation <- training <- service <- clients. A stage may import any stage to its left, never one to its right.

Every .py file of every stage folder is parsed with `ast`, so that an import anywhere counts: at module level,
inside a function or a `TYPE_CHECKING` block, `import lidarplace.x`, `from lidarplace.x import y`,
`from lidarplace import x`, relative imports, and `importlib.import_module("lidarplace.x")` with a literal name.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "lidarplace"
STAGES = ["scans", "models", "index", "localisation", "evaluation", "training", "service", "clients"]  # left to right
RANK = {stage: rank for rank, stage in enumerate(STAGES)}


def package_dirs() -> dict[str, str]:
    """pyproject's `[tool.setuptools.package-dir]`: import name -> folder."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return config["tool"]["setuptools"]["package-dir"]


def module_name(path: Path, stage: str) -> str:
    """The dotted name `path` (a file of the folder `stage`) is imported as."""
    parts = [PACKAGE, stage, *path.relative_to(ROOT / stage).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def stage_of(dotted: str) -> str | None:
    """The stage an absolute module name belongs to; None for names outside `lidarplace.<stage>`."""
    parts = dotted.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == PACKAGE and parts[1] in RANK else None


def imported_names(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str, str]]:
    """(line, absolute module name, source text) for every import in `tree`, relative ones resolved."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, f"import {alias.name}") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            text = f"from {'.' * node.level}{node.module or ''} import {', '.join(a.name for a in node.names)}"
            # `from lidarplace import service` imports the stage `service`; `from lidarplace.x import y`
            # imports x (and maybe its submodule y, which is in the same stage)
            if origin == PACKAGE:
                found += [(node.lineno, f"{origin}.{alias.name}", text) for alias in node.names]
            else:
                found.append((node.lineno, origin, text))
        elif (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)
              and (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module"
                   or isinstance(node.func, ast.Name) and node.func.id in ("import_module", "__import__"))):
            found.append((node.lineno, node.args[0].value, ast.unparse(node)))
    return sorted(found)


def violations(stage: str) -> list[str]:
    """'file:line: import ... (stage imports a stage to its right)' for each bad import of one stage folder."""
    bad = []
    for path in sorted((ROOT / stage).rglob("*.py")):
        module = module_name(path, stage)
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, target, text in imported_names(tree, module, path.name == "__init__.py"):
            other = stage_of(target)
            if other is not None and RANK[other] > RANK[stage]:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {text} ({stage} imports {other}, a stage to its right)")
    return bad


def test_every_installed_stage_has_a_place_in_the_order():
    dirs = package_dirs()
    stages = {name.split(".", 1)[1]: folder for name, folder in dirs.items() if name != PACKAGE}
    assert stages == {stage: stage for stage in STAGES}, "pyproject's package-dir and the stage order disagree"
    for stage in STAGES:
        assert (ROOT / stage / "__init__.py").is_file(), stage
        assert len(list((ROOT / stage).rglob("*.py"))) > 1, f"{stage}/ has no modules: is the folder right?"


def test_no_stage_imports_a_stage_to_its_right():
    bad = [entry for stage in STAGES for entry in violations(stage)]
    assert not bad, "imports against the arrows " + " <- ".join(STAGES) + ":\n" + "\n".join(bad)


def test_the_root_package_imports_no_stage():
    """`lidarplace/__init__.py` runs before any stage is imported, so an import of a stage there is one of
    every stage."""
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        names = imported_names(tree, PACKAGE, path.name == "__init__.py")
        assert not [(line, text) for line, target, text in names if stage_of(target)], path


def test_the_checker_sees_every_kind_of_import():
    source = (
        "import lidarplace.service.app\n"
        "from lidarplace.training import loop\n"
        "from lidarplace import clients\n"
        "def f():\n"
        "    from ...service.jobs import kinds\n"
        "    from ... import training\n"
        "    importlib.import_module('lidarplace.service')\n"
        "from lidarplace import models\n"
        "from . import other\n"
    )
    names = imported_names(ast.parse(source), "lidarplace.evaluation.sub.mod", is_package=False)
    assert [(line, stage_of(target)) for line, target, _ in names] == [
        (1, "service"), (2, "training"), (3, "clients"), (5, "service"), (6, "training"), (7, "service"),
        (8, "models"), (9, "evaluation")]
