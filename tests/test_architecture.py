"""The layers of docs/architecture.md: a module imports only from its own layer or the
layers above it."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "jaxdea"

# the layers, from the model down to the front ends; `_misc` and `_plot` (files and
# figures) are leaves that import nothing of the physics, so every layer may use them
LAYERS = [
    {"constants", "_errors", "_misc", "_plot", "_params", "_model", "_statics", "_inputs", "units"},
    {"_linalg", "_integrate", "_rodas", "_simulate", "_xla", "_cache"},
    {"_rig", "_law", "_control", "_feedforward", "_observe", "_model_observer", "_identify", "_heart", "_records",
     "_matfile"},
    {"_tuning", "_deploy", "_campaigns", "_design"},
    {"cli", "_reproduce", "__init__", "__main__"},
]
LEAVES = {"_misc", "_plot", "constants", "_errors"}


def _modules():
    """`(name, file)` of every module; a subpackage (`cli`) counts as one module."""
    for p in sorted(PACKAGE.glob("*.py")):
        yield p.stem, p
    for d in sorted(q for q in PACKAGE.iterdir() if (q / "__init__.py").exists()):
        for p in sorted(d.glob("*.py")):
            yield d.name, p


def _imports(path: Path):
    """The jaxdea modules a file imports (relative imports out of its own folder)."""
    depth = 1 if path.parent == PACKAGE else 2
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == depth:
            yield from ([node.module.split(".")[0]] if node.module else [a.name for a in node.names])


def test_every_module_has_a_layer():
    layer = {m for ms in LAYERS for m in ms}
    assert {m for m, _ in _modules()} == layer


def test_modules_import_only_upwards():
    layer = {m: i for i, ms in enumerate(LAYERS) for m in ms}
    wrong = [f"{m} ({p.name}) imports {t}" for m, p in _modules() for t in _imports(p)
             if t in layer and layer[t] > layer[m]]
    assert not wrong, wrong


def test_leaves_import_no_physics():
    wrong = [f"{m} imports {t}" for m in sorted(LEAVES) for t in _imports(PACKAGE / f"{m}.py") if t not in LEAVES]
    assert not wrong, wrong
