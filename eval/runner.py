"""Execute grid runs locally or on a Dask cluster, with an on-disk cache and atomic writes.

Each finished run is written to ``<out>/runs/<run_id>.npz`` (its result row as JSON plus its
logs) through a temporary file and ``os.replace``, so an interrupted sweep leaves only whole
files; a rerun skips every run whose file exists. ``results.csv`` is rebuilt from the cache,
in grid order, when all runs are done. Backends only decide where ``eval.grid.execute`` runs:
"local" uses a process pool (``jobs`` processes; 1 runs in this process), "dask" submits one
task per run to a ``dask.distributed`` cluster (``address``, or a ``LocalCluster`` on
127.0.0.1 with ``jobs`` single-threaded worker processes). Results are bit-identical across
backends because every run is deterministic given its spec.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from eval.grid import RunSpec, execute
from viscobal_env.errors import ConfigError

COLUMNS = (
    "controller", "gain_index", "w_u", "alpha", "noisy", "coulomb", "seed", "stable", "state_cost", "snap_cost",
    "peak_jerk", "slip_fraction", "outcome", "reason", "scenario", "duration", "com_ref_y", "com_ref_z",
)  # fmt: skip
BACKENDS = ("local", "dask")


def cache_path(out_dir: Path, spec: RunSpec) -> Path:
    """Where the result of ``spec`` is cached."""
    return Path(out_dir) / "runs" / f"{spec.run_id}.npz"


def atomic_write(path: Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write ``path`` through a temporary file in the same directory and ``os.replace``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_run(out_dir: Path, spec: RunSpec, result: dict) -> Path:
    """Cache one run's result atomically."""
    path = cache_path(out_dir, spec)
    atomic_write(path, lambda fh: np.savez_compressed(fh, row=json.dumps(result["row"]), **result["arrays"]))
    return path


def read_run(out_dir: Path, spec: RunSpec) -> tuple[dict, dict[str, np.ndarray]]:
    """The cached (row, arrays) of ``spec``."""
    with np.load(cache_path(out_dir, spec)) as data:
        row = json.loads(str(data["row"]))
        arrays = {k: data[k] for k in data.files if k != "row"}
    return row, arrays


def read_row(out_dir: Path, spec: RunSpec) -> dict:
    """The cached result row of ``spec``."""
    with np.load(cache_path(out_dir, spec)) as data:
        return json.loads(str(data["row"]))


def write_results_csv(path: Path, rows: Sequence[dict]) -> Path:
    """``results.csv``: one row per run, floats written with full precision (repr)."""

    def cell(value):
        if isinstance(value, float):
            return repr(value) if math.isfinite(value) else str(value)
        return value

    def write(fh):
        text = io.StringIO()
        writer = csv.writer(text, lineterminator="\n")
        writer.writerow(COLUMNS)
        for row in rows:
            writer.writerow([cell(row[c]) for c in COLUMNS])
        fh.write(text.getvalue().encode())

    atomic_write(Path(path), write)
    return Path(path)


def read_results_csv(path: Path) -> list[dict]:
    """Rows of ``results.csv`` with their types restored."""
    ints, bools = {"gain_index", "seed"}, {"noisy", "coulomb", "stable"}
    strings = {"controller", "outcome", "reason", "scenario"}
    out = []
    with open(path, newline="") as fh:
        for raw in csv.DictReader(fh):
            row = {}
            for key, value in raw.items():
                if key in ints:
                    row[key] = int(value)
                elif key in bools:
                    row[key] = value == "True"
                elif key in strings:
                    row[key] = value
                else:
                    row[key] = float(value)
            out.append(row)
    return out


class _Progress:
    """A one-line text progress bar on stderr."""

    def __init__(self, total: int, done: int, enabled: bool) -> None:
        self.total, self.done, self.enabled = total, done, enabled
        self.start = time.perf_counter()
        self.new = 0

    def advance(self, label: str) -> None:
        self.done += 1
        self.new += 1
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        rate = (time.perf_counter() - self.start) / self.new
        bar = "#" * filled + "." * (width - filled)
        print(
            f"\r[{bar}] {self.done}/{self.total} runs, {rate:.2f} s/run  {label[:48]:<48}",
            end="",
            file=sys.stderr,
            flush=True,
        )

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr, flush=True)


def _local(todo: Sequence[RunSpec], jobs: int) -> Iterable[tuple[RunSpec, dict]]:
    if jobs == 1:
        for spec in todo:
            yield spec, execute(spec)
        return
    pool = ProcessPoolExecutor(max_workers=jobs)
    try:
        futures = {pool.submit(execute, spec): spec for spec in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _dask(todo: Sequence[RunSpec], jobs: int, address: str | None) -> Iterable[tuple[RunSpec, dict]]:
    try:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise ConfigError("--backend dask needs dask.distributed: pip install 'viscobal[dask]'") from exc
    cluster = None
    if address is None:
        cluster = LocalCluster(
            n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
        )
    client = Client(address if address is not None else cluster)
    try:
        futures = client.map(execute, list(todo), key=[f"viscobal-{spec.run_id}" for spec in todo])
        specs = {future.key: spec for future, spec in zip(futures, todo, strict=False)}
        for future in dask_completed(futures):
            yield specs[future.key], future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_grid(
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    on_result: Callable[[RunSpec], None] | None = None,
) -> list[dict]:
    """Execute every spec not cached yet, then write ``results.csv``; returns its rows.

    Args:
        specs: the runs, in the order of ``results.csv``.
        out_dir: output directory (``runs/`` cache and ``results.csv``).
        jobs: worker processes (default: the machine's CPU count).
        backend: "local" or "dask".
        address: a Dask scheduler address (tcp://HOST:PORT); None starts a local cluster.
        progress: print a progress bar on stderr.
        on_result: called after each run is cached (tests use it to interrupt a sweep).

    Raises:
        ConfigError: unknown backend, jobs < 1, or an address with the local backend.
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if address is not None and backend != "dask":
        raise ConfigError("--address is only meaningful with --backend dask")
    jobs = jobs if jobs is not None else (os.cpu_count() or 1)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be an integer >= 1, got {jobs!r}")
    if len(set(specs)) != len(specs):
        raise ConfigError("specs must be unique")
    out_dir = Path(out_dir)
    todo = [spec for spec in specs if not cache_path(out_dir, spec).exists()]
    bar = _Progress(len(specs), len(specs) - len(todo), progress)
    stream = _local(todo, jobs) if backend == "local" else _dask(todo, jobs, address)
    try:
        for spec, result in stream:
            write_run(out_dir, spec, result)
            bar.advance(spec.run_id)
            if on_result is not None:
                on_result(spec)
    finally:
        bar.close()
    rows = [read_row(out_dir, spec) for spec in specs]
    write_results_csv(out_dir / "results.csv", rows)
    return rows
