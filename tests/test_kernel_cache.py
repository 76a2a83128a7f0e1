"""The compiled-kernel cache cannot serve stale machine code (``viscobal_env.jit``)."""

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from viscobal_env import jit

ROOT = Path(__file__).parents[1]

_RUN = "import toy.caller as c; print(c.f(), sum(c.f.stats.cache_hits.values()))"


def _write_toy(root: Path, value: int) -> None:
    (root / "toy").mkdir(exist_ok=True)
    (root / "toy" / "__init__.py").write_text("")
    (root / "toy" / "callee.py").write_text(
        textwrap.dedent(f"""
        from viscobal_env.jit import kernel
        VALUE = {value}

        @kernel
        def g():
            return VALUE
        """)
    )
    (root / "toy" / "caller.py").write_text(
        textwrap.dedent("""
        from viscobal_env.jit import kernel
        from toy.callee import g

        @kernel
        def f():
            return g() + 100
        """)
    )


def _run(root: Path) -> tuple[int, int]:
    env = {**os.environ, "VISCOBAL_CACHE_DIR": str(root / "cache"), "PYTHONPATH": f"{root}{os.pathsep}{ROOT}"}
    out = subprocess.run([sys.executable, "-c", _RUN], cwd=root, env=env, capture_output=True, text=True, check=True)
    value, hits = out.stdout.split()
    return int(value), int(hits)


def test_editing_a_callee_in_another_file_recompiles_its_caller(tmp_path):
    _write_toy(tmp_path, 1)
    assert _run(tmp_path) == (101, 0)  # compiled
    assert _run(tmp_path) == (101, 1)  # loaded from the cache
    _write_toy(tmp_path, 2)  # only callee.py changes; plain numba would still load f's old code
    assert _run(tmp_path) == (102, 0)
    assert _run(tmp_path) == (102, 1)


def test_the_cache_key_covers_every_project_file_a_kernel_module_imports():
    closure = {p.relative_to(ROOT).as_posix() for p in jit.import_closure(ROOT / "viscobal_env" / "env_kernels.py")}
    assert {"viscobal_env/env_kernels.py", "viscobal_env/kernels.py", "viscobal_env/layout.py"} <= closure
    assert "viscobal_env/jit.py" in closure and "viscobal_env/__init__.py" in closure
    assert not any(p.startswith(("controllers/", "agents/", "eval/")) for p in closure)


def test_every_compiled_function_of_the_project_goes_through_kernel():
    offenders = []
    for path in ROOT.glob("*/**/*.py"):
        if path.parts[len(ROOT.parts)] in {"tests", "build"} or path == ROOT / "viscobal_env" / "jit.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] if not isinstance(node, ast.FunctionDef) else []
                decorators = [ast.unparse(d) for d in getattr(node, "decorator_list", [])]
                if "numba" in names or any(
                    "jit" in d and d != "kernel" and not d.startswith("kernel(") for d in decorators
                ):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
                if isinstance(node, ast.ImportFrom) and node.module == "numba" and "njit" in names:
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert offenders == [], f"use viscobal_env.jit.kernel instead of numba's decorators: {offenders}"
