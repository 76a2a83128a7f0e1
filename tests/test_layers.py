"""The layers point one way: a package imports only the layers below it (function-level imports too).

viscobal (command line, benchmarks)  ->  every layer
train   ->  agents, eval, viscobal_env
eval    ->  agents, controllers, viscobal_env
agents  ->  controllers, viscobal_env
controllers  ->  viscobal_env
viscobal_env ->  nothing of the project
"""

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1]
LAYERS = {"viscobal_env", "controllers", "agents", "eval", "train", "viscobal"}
ALLOWED = {
    "viscobal_env": set(),
    "controllers": {"viscobal_env"},
    "agents": {"controllers", "viscobal_env"},
    "eval": {"agents", "controllers", "viscobal_env"},
    "train": {"agents", "eval", "viscobal_env"},
    "viscobal": LAYERS,
}


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):  # every scope, not just the top
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name.split(".")[0]) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module.split(".")[0]))
    return out


def test_no_import_runs_up_the_layers():
    violations = []
    for layer, allowed in ALLOWED.items():
        for path in sorted((ROOT / layer).rglob("*.py")):
            for line, top in _imports(path):
                if top in LAYERS and top != layer and top not in allowed:
                    violations.append(f"{path.relative_to(ROOT)}:{line} imports {top}")
    assert violations == []


def test_the_walk_sees_function_level_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from controllers.registry import make_controller\n")
    assert _imports(probe) == [(2, "controllers")]
