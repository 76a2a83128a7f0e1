"""Compiled kernels whose on-disk cache cannot go stale: the ``kernel`` decorator.

numba's ``cache=True`` keys a cached kernel on its own source file only. A kernel that calls
a kernel of another file, or reads a module-level constant imported from one, has that code
compiled into it; after an edit of the other file numba still loads the old machine code.

``kernel`` closes that hole: it compiles with ``njit(cache=True, error_model="numpy")`` into
a cache directory named after a hash of the kernel's source file *and of every project file it
imports, transitively* (plus the numba and Python versions). An edit of any of those files
gives a new directory, so a kernel is recompiled whenever anything it can depend on changed.
The directory is ``$VISCOBAL_CACHE_DIR``, else ``$XDG_CACHE_HOME/viscobal/numba``, else
``~/.cache/viscobal/numba``, with one sub-directory per key; if none can be written,
a directory under the system's temporary directory is used.

"Project files" are the modules found under the same source root as the kernel's package (the
directory that holds ``viscobal_env/``, ``controllers/``, ...); third-party imports are covered
by the numba version in the key and by numba's own checks.
"""

from __future__ import annotations

import ast
import hashlib
import os
import sys
import tempfile
from collections.abc import Callable
from functools import cache, lru_cache
from pathlib import Path

import numba
from numba.core import config as numba_config

#: Options of every kernel: numpy semantics for division by zero etc. (no exceptions in the hot path).
KERNEL_OPTIONS = {"cache": True, "error_model": "numpy"}


def kernel(fn: Callable | None = None, **options):
    """``numba.njit`` with ``KERNEL_OPTIONS`` and a cache keyed by the kernel's import closure.

    Use as ``@kernel`` or ``@kernel(fastmath=False)``; extra options go to ``njit``.
    """

    def decorate(f: Callable):
        previous = numba_config.CACHE_DIR
        numba_config.CACHE_DIR = str(cache_dir_for(f.__code__.co_filename))
        try:  # numba picks the cache directory when the dispatcher is created, i.e. here
            return numba.njit(**{**KERNEL_OPTIONS, **options})(f)
        finally:
            numba_config.CACHE_DIR = previous

    return decorate(fn) if fn is not None else decorate


def cache_dir_for(source_file: str | os.PathLike) -> Path:
    """The cache directory of the kernels defined in ``source_file``."""
    return _cache_base() / source_key(str(Path(source_file).resolve()))


@cache
def source_key(source_file: str) -> str:
    """Hash of ``source_file`` and of its project imports (transitively), numba and Python versions."""
    digest = hashlib.sha256(f"numba {numba.__version__} python {sys.version}".encode())
    for path in sorted(import_closure(Path(source_file))):
        digest.update(str(path.name).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:20]


def import_closure(source_file: Path) -> set[Path]:
    """``source_file`` and every project module it imports, directly or through others.

    The project root is the directory above the top-level package of ``source_file``.
    """
    source_file = source_file.resolve()
    root = _source_root(source_file)
    seen: set[Path] = set()
    todo = [source_file]
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        todo.extend(_imported_files(path, root))
    return seen


def _source_root(path: Path) -> Path:
    """The directory above the outermost package (directory with ``__init__.py``) holding ``path``."""
    root = path.parent
    while (root / "__init__.py").exists():
        root = root.parent
    return root


def _module_file(root: Path, module: str) -> Path | None:
    base = root.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _package_of(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] != "__init__" else parts[:-1])


def _imported_files(path: Path, root: Path) -> list[Path]:
    """Project files that ``path`` imports: the modules, their packages' ``__init__``, submodules."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    names: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import: resolve against this file's package
                package = _package_of(path, root).split(".")
                base = ".".join(package[: len(package) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            names.append(base)
            names += [f"{base}.{alias.name}" for alias in node.names]  # "from pkg import submodule"
    files = []
    for name in names:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):  # a module imports its packages' __init__ too
            found = _module_file(root, ".".join(parts[:i]))
            if found is not None:
                files.append(found)
    return files


@lru_cache(maxsize=1)
def _cache_base() -> Path:
    explicit = os.environ.get("VISCOBAL_CACHE_DIR")
    xdg = os.environ.get("XDG_CACHE_HOME")
    candidates = [Path(explicit)] if explicit else []
    candidates.append((Path(xdg) if xdg else Path.home() / ".cache") / "viscobal" / "numba")
    candidates.append(Path(tempfile.gettempdir()) / f"viscobal-numba-{os.getuid() if hasattr(os, 'getuid') else 0}")
    for base in candidates:
        try:
            base.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryFile(dir=base):
                pass
        except OSError:
            continue
        return base
    raise OSError(f"no writable directory for compiled kernels among {[str(c) for c in candidates]}")
