"""The package's layers (addon/__init__.py): core → scene → render → ui → operators → registration
→ cli. Every import inside the package goes to its own layer or one below it, and nothing inside
imports the scripting facade ``api``: read from the code's own import statements."""
from __future__ import annotations

import ast
import os

from conftest import ROOT

# lower number: lower layer; a module's layer is that of its longest matching prefix
LAYERS = {"addon.core": 0, "addon.scene": 1, "addon.render": 2, "addon.ui": 3, "operators": 4,
          "addon.registration": 5, "addon.api": 5, "addon.cli": 6, "addon.farm": 6}


def _layer(module: str):
    best = None
    for prefix, rank in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            best = rank if best is None else max(best, rank)
    return best


def _modules():
    for top in ("addon", "operators"):
        for folder, _, files in os.walk(os.path.join(ROOT, top)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(folder, f)
                    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
                    yield path, rel[: -len(".__init__")] if rel.endswith(".__init__") else rel, f == "__init__.py"


def _imports(path, module, is_package):
    """(target module, line) of every relative import in the file."""
    tree = ast.parse(open(path, encoding="utf-8").read())
    package = module.split(".") if is_package else module.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)] + ([node.module] if node.module else [])
            for alias in node.names:
                target = ".".join(base + [alias.name])
                yield (target if _layer(target) is not None else ".".join(base)), node.lineno


def test_no_import_goes_up_a_layer_and_none_imports_the_facade():
    up, facade, seen = [], [], 0
    for path, module, is_package in _modules():
        mine = _layer(module)
        for target, line in _imports(path, module, is_package):
            seen += 1
            theirs = _layer(target)
            if mine is not None and theirs is not None and theirs > mine:
                up.append(f"{module}:{line} imports {target}")
            if target == "addon.api" and module != "addon.api":
                facade.append(f"{module}:{line}")
    assert seen > 200  # the package's imports were read
    assert not up, "imports that go up a layer:\n" + "\n".join(up)
    assert not facade, "modules importing the scripting facade: " + ", ".join(facade)


def test_the_check_sees_an_import_that_goes_up(tmp_path):
    """The rule on a made-up module: a scene module importing the render layer is reported."""
    bad = tmp_path / "bad.py"
    bad.write_text("from ..render import engine\nfrom ..core import mesh\n")
    found = [(t, _layer(t)) for t, _ in _imports(str(bad), "addon.scene.bad", False)]
    assert found == [("addon.render.engine", 2), ("addon.core.mesh", 0)]
    assert _layer("addon.scene.bad") == 1
