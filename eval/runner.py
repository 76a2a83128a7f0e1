"""Execute grid runs locally or on a Dask cluster, with a validated on-disk cache and atomic writes.

Cache: each finished run is written to ``<out>/runs/<run_id>.npz``, holding its result row (as
JSON), its logs, and a ``meta`` record with the run's spec (the ``RunSpec`` or ``AgentSpec``
fields), its version (``spec_version``: for a controller run ``code_version``, the package version +
hashes of the gain file and of the sources that determine results; for an agent run also the hash
of the agent code and of the agent's own files, so retraining it invalidates its runs) and a sha256
checksum over spec, version, row and log bytes. A rerun reuses an
entry only if it loads, its spec and version equal the requested ones and its checksum verifies;
any other entry (truncated, empty, copied from another run, written by another version, edited) is
recomputed and overwritten, and counted per reason in ``Sweep.invalid``. ``results.csv`` is
written, in grid order, from the rows of validated or just-written entries. Every file goes through
a temporary file and ``os.replace``, so an interrupted sweep leaves only whole files, and gets the
mode the umask gives any new file.

Backends only decide where ``eval.grid.execute`` runs: "local" uses a process pool (``jobs``
processes; 1 runs in this process) whose workers end when the sweep's process dies, even by
SIGKILL; "dask" submits one task per run to a ``dask.distributed`` scheduler at ``address``, or to
a ``LocalCluster`` of ``jobs`` single-threaded worker processes that listens on 127.0.0.1 only,
serves no dashboard, and accepts only TLS connections holding its temporary self-signed
credentials, so no other local process can submit to it. SIGINT or SIGTERM during a sweep raises
``Interrupted``: queued runs are cancelled, the pool or cluster is shut down, finished runs stay
cached. Results are bit-identical across backends because every run is deterministic given its spec.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes
import functools
import hashlib
import io
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

import agents
import controllers
import viscobal_env
from controllers.registry import GAIN_FILE
from eval.grid import AgentSpec, RunSpec, agent_files_hash, execute
from viscobal_env.errors import ConfigError

COLUMNS = (
    "controller", "gain_index", "w_u", "alpha", "noisy", "coulomb", "seed", "stable", "state_cost", "snap_cost",
    "peak_jerk", "slip_fraction", "outcome", "reason", "scenario", "duration", "com_ref_y", "com_ref_z",
    "policy_kind",
)  # fmt: skip
#: A run of the grid: a controller's (``RunSpec``) or a learned agent's (``AgentSpec``).
Spec = RunSpec | AgentSpec
BACKENDS = ("local", "dask")
#: Seconds to wait for the Dask scheduler given by ``address``.
CONNECT_TIMEOUT_S = 10.0
#: Why a cache entry is not reused (the keys of ``Sweep.invalid``).
UNREADABLE, NO_META, SPEC_MISMATCH, VERSION_MISMATCH, CHECKSUM_MISMATCH = (
    "unreadable", "without metadata", "spec mismatch", "version mismatch", "checksum mismatch",
)  # fmt: skip
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
_PARENT_POLL_S = 0.5
_ORPHAN_EXIT = 1


class CacheError(ValueError):
    """A cache entry exists but cannot be reused; ``reason`` is one of the reason constants."""

    def __init__(self, path: Path, reason: str, detail: str) -> None:
        self.path, self.reason = path, reason
        super().__init__(f"cache entry {path}: {reason}: {detail}")


class Interrupted(KeyboardInterrupt):
    """A sweep was stopped by the signal ``signum`` (SIGINT or SIGTERM); finished runs are cached."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


@dataclass(frozen=True)
class Sweep:
    """What ``run_grid`` did.

    Attributes:
        rows: the rows of ``results.csv``, in grid order.
        executed: runs executed by this call (missing or invalid in the cache).
        reused: valid cache entries reused.
        invalid: cache entries that existed but were invalid, hence recomputed, per reason.
    """

    rows: list[dict]
    executed: int
    reused: int
    invalid: dict[str, int]


@functools.cache
def code_version() -> str:
    """The version tag of everything that determines a run's result; computed once per process.

    ``viscobal_env.__version__``, then the first 16 hex digits of the sha256 of the gain file's
    bytes and of the sources' bytes (``viscobal_env/*.py``, ``controllers/*.py``, ``eval/episode.py``,
    ``eval/grid.py``, ``eval/metrics.py``, each hashed after its package-relative name, in name order), e.g.
    ``"0.1.0+gains.0123456789abcdef+src.fedcba9876543210"``. Editing any of them changes it.
    """
    eval_dir = Path(__file__).parent
    sources = [
        *Path(viscobal_env.__file__).parent.glob("*.py"),
        *Path(controllers.__file__).parent.glob("*.py"),
        eval_dir / "episode.py",
        eval_dir / "grid.py",
        eval_dir / "metrics.py",
    ]
    digest = hashlib.sha256()
    for name, path in sorted((f"{p.parent.name}/{p.name}", p) for p in sources):
        _feed(digest, name.encode())
        _feed(digest, path.read_bytes())
    gains = hashlib.sha256(GAIN_FILE.read_bytes()).hexdigest()
    return f"{viscobal_env.__version__}+gains.{gains[:16]}+src.{digest.hexdigest()[:16]}"


@functools.cache
def agent_code_version() -> str:
    """``code_version()`` plus the first 16 hex digits of the sha256 of the agent code.

    The agent code: ``agents/*.py`` and ``eval/agent_episode.py`` (hashed as ``code_version``
    hashes its sources), e.g. ``"...+src.fedcba9876543210+agents.0123456789abcdef"``.
    """
    sources = [*Path(agents.__file__).parent.glob("*.py"), Path(__file__).parent / "agent_episode.py"]
    digest = hashlib.sha256()
    for name, path in sorted((f"{p.parent.name}/{p.name}", p) for p in sources):
        _feed(digest, name.encode())
        _feed(digest, path.read_bytes())
    return f"{code_version()}+agents.{digest.hexdigest()[:16]}"


def spec_version(spec: Spec) -> str:
    """The version a cache entry of ``spec`` must carry to be reused.

    A controller run: ``code_version()``. An agent run: ``agent_code_version()`` and the sha256 of
    the agent's card, model and normalisation statistics (``eval.grid.agent_files_hash``), as
    ``"...+agents.0123456789abcdef+files.<64 hex digits>"``.
    """
    if isinstance(spec, AgentSpec):
        return f"{agent_code_version()}+files.{agent_files_hash(spec.run_dir)}"
    return code_version()


def _feed(digest, data: bytes) -> None:
    """Hash ``data`` with its length first, so that consecutive fields cannot run into each other."""
    digest.update(len(data).to_bytes(8, "little"))
    digest.update(data)


def _checksum(spec: dict, version: str, row_json: str, arrays: dict[str, np.ndarray]) -> str:
    """sha256 (hex) over the spec, the version, the row JSON and every log's name, dtype, shape and bytes."""
    digest = hashlib.sha256()
    _feed(digest, json.dumps({"spec": spec, "version": version}, sort_keys=True).encode())
    _feed(digest, row_json.encode())
    for key in sorted(arrays):
        array = np.ascontiguousarray(arrays[key])
        _feed(digest, json.dumps([key, array.dtype.str, array.shape]).encode())
        _feed(digest, array.tobytes())
    return digest.hexdigest()


def cache_path(out_dir: Path, spec: Spec) -> Path:
    """Where the result of ``spec`` is cached."""
    return Path(out_dir) / "runs" / f"{spec.run_id}.npz"


def atomic_write(path: Path, write: Callable[[io.BufferedWriter], None]) -> None:
    """Write ``path`` through a temporary file in the same directory and ``os.replace``.

    The temporary file is created with mode 0o666 minus the umask, as ``open`` would create
    ``path`` itself (``tempfile.mkstemp`` would give 0o600); it is removed if writing fails.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.urandom(8).hex()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_run(out_dir: Path, spec: Spec, result: dict) -> dict:
    """Cache one run's result atomically, with its spec, version and checksum; returns its row as stored."""
    row_json = json.dumps(result["row"])
    arrays = result["arrays"]
    spec_fields, version = asdict(spec), spec_version(spec)
    meta = {"spec": spec_fields, "version": version, "checksum": _checksum(spec_fields, version, row_json, arrays)}
    atomic_write(
        cache_path(out_dir, spec), lambda fh: np.savez_compressed(fh, row=row_json, meta=json.dumps(meta), **arrays)
    )
    return json.loads(row_json)


def read_run(out_dir: Path, spec: Spec) -> tuple[dict, dict[str, np.ndarray]]:
    """The cached (row, arrays) of ``spec``, validated against ``spec`` and ``spec_version(spec)``.

    Raises:
        FileNotFoundError: nothing is cached for ``spec``.
        CacheError: the entry cannot be decoded, has no metadata (written before entries had
            any), was written for another spec or by another code version (or, for an agent run,
            from other agent files), or fails its checksum.
    """
    path = cache_path(out_dir, spec)
    try:
        with np.load(path) as data:
            meta_json = str(data["meta"]) if "meta" in data.files else None
            row_json = str(data["row"])
            arrays = {k: data[k] for k in data.files if k not in ("row", "meta")}
        meta = json.loads(meta_json) if meta_json is not None else None
        if meta is not None and not isinstance(meta, dict):
            raise ValueError(f"meta must be a JSON object, found {type(meta).__name__}")
    except FileNotFoundError:
        raise
    except Exception as exc:  # a damaged file fails in zipfile, zlib, numpy's format parser or json, variously
        raise CacheError(path, UNREADABLE, f"{type(exc).__name__}: {exc}") from exc
    if meta is None:
        raise CacheError(path, NO_META, "written by a viscobal that did not record spec, version and checksum")
    expected = asdict(spec)
    if meta.get("spec") != expected:
        raise CacheError(path, SPEC_MISMATCH, f"expected spec {expected}, found {meta.get('spec')}")
    version = spec_version(spec)
    if meta.get("version") != version:
        raise CacheError(path, VERSION_MISMATCH, f"expected version {version}, found {meta.get('version')}")
    actual = _checksum(meta["spec"], meta["version"], row_json, arrays)
    if meta.get("checksum") != actual:
        raise CacheError(path, CHECKSUM_MISMATCH, f"contents hash to {actual}, recorded {meta.get('checksum')}")
    return json.loads(row_json), arrays


def discard_invalid(out_dir: Path, spec: Spec) -> None:
    """Remove the cache entry of ``spec`` if it exists but is invalid (nothing can reuse it)."""
    try:
        read_run(out_dir, spec)
    except FileNotFoundError:
        pass
    except CacheError as exc:
        exc.path.unlink()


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


def read_typed_csv(path: str | Path, *, ints: set[str], bools: set[str], strings: set[str]) -> list[dict]:
    """Rows of a CSV written by this package with their types restored.

    ``ints`` become ints (an empty cell None), ``bools`` bools ("True"/"False"), ``strings`` stay
    strings, every other column becomes a float.
    """
    out = []
    with open(path, newline="") as fh:
        for raw in csv.DictReader(fh):
            row: dict = {}
            for key, value in raw.items():
                if key in ints:
                    row[key] = int(value) if value != "" else None
                elif key in bools:
                    row[key] = value == "True"
                elif key in strings:
                    row[key] = value
                else:
                    row[key] = float(value)
            out.append(row)
    return out


def read_results_csv(path: Path) -> list[dict]:
    """Rows of ``results.csv`` with their types restored."""
    return read_typed_csv(
        path,
        ints={"gain_index", "seed"},
        bools={"noisy", "coulomb", "stable"},
        strings={"controller", "outcome", "reason", "scenario", "policy_kind"},
    )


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
        if self.enabled and self.new:  # end the bar's line, if one was drawn
            print(file=sys.stderr, flush=True)


def _set_pdeathsig(signum: int) -> bool:
    """Ask Linux to send ``signum`` to this process when its parent dies; False where that is unavailable."""
    if sys.platform != "linux":
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    return libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) == 0


def _poll_parent(parent: int) -> None:
    """End this process as soon as its parent is no longer ``parent`` (it died and we were re-parented)."""
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(_ORPHAN_EXIT)


def _worker_init(parent: int) -> None:
    """Pool-worker initializer: end with the sweep's process ``parent``, and leave SIGINT to it.

    SIGKILL of the parent cannot be caught, so each worker watches for the parent's death itself:
    on Linux the kernel sends it SIGTERM then (PR_SET_PDEATHSIG; it fires when the thread that
    forked the worker ends, and ``run_grid`` feeds its pool from the calling thread for the whole
    sweep); elsewhere, or if prctl fails, a daemon thread polls ``os.getppid()``. Checking the
    parent after arming closes the race with a parent that died before. SIGTERM gets its default
    action back, since a forked worker inherits ``run_grid``'s handler, which would raise inside a
    run instead of ending the worker; SIGINT is ignored, since a terminal's Ctrl-C reaches the
    whole process group and the parent shuts the pool down.
    """
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if not _set_pdeathsig(signal.SIGTERM):
        threading.Thread(target=_poll_parent, args=(parent,), name="viscobal-parent-watch", daemon=True).start()
    if os.getppid() != parent:
        os._exit(_ORPHAN_EXIT)


def process_pool(jobs: int) -> ProcessPoolExecutor:
    """A pool of ``jobs`` processes that end when this process dies, even by SIGKILL (``_worker_init``).

    Workers are direct children of this process, as the parent check needs: forked on Linux
    (Python's default there before 3.14), spawned elsewhere; never from a forkserver.
    """
    context = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
    return ProcessPoolExecutor(max_workers=jobs, mp_context=context, initializer=_worker_init, initargs=(os.getpid(),))


def _local(todo: Sequence[Spec], jobs: int) -> Iterable[tuple[Spec, dict]]:
    if jobs == 1:
        for spec in todo:
            yield spec, execute(spec)
        return
    pool = process_pool(jobs)
    try:
        futures = {pool.submit(execute, spec): spec for spec in todo}
        for future in as_completed(futures):
            yield futures[future], future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def local_dask_cluster(jobs: int):
    """A ``distributed.LocalCluster`` that only this process can use.

    ``jobs`` single-threaded worker processes; scheduler, nanny and workers listen on 127.0.0.1
    only and speak TLS with temporary self-signed credentials (``Security.temporary()``) that
    only this process holds, so a client without them cannot connect, let alone submit. No
    dashboard: the scheduler's Bokeh dashboard is off, and the HTTP servers that scheduler and
    workers always start have no routes (every request is a 404) and bind a free port, not 8787.

    Raises:
        ConfigError: the ``cryptography`` package (for the credentials) is not installed.
    """
    import dask
    from distributed import LocalCluster
    from distributed.security import Security

    try:
        security = Security.temporary()
    except ImportError as exc:
        raise ConfigError(
            "--backend dask without --address starts a TLS-secured local cluster, which needs the "
            "cryptography package: pip install 'viscobal[dask]'"
        ) from exc
    # Nannies pass this configuration on to their worker processes.
    with dask.config.set({"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}):
        return LocalCluster(
            n_workers=jobs, threads_per_worker=1, processes=True, host="127.0.0.1", protocol="tls", security=security,
            dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False}, worker_dashboard_address=None,
        )  # fmt: skip


def _connect(address: str):
    """A ``distributed.Client`` of the scheduler at ``address``, within ``CONNECT_TIMEOUT_S``.

    Raises:
        ConfigError: the address is malformed or no scheduler answered there in time.
    """
    from distributed import Client

    expected = "--address must be tcp://HOST:PORT of a running Dask scheduler"
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S)
    except ValueError as exc:
        raise ConfigError(f"{expected}, got {address!r}: {exc}") from exc
    except OSError as exc:
        root = exc  # distributed retries until the timeout; the innermost exception is the last attempt's error
        while root.__cause__ is not None or root.__context__ is not None:
            root = root.__cause__ or root.__context__
        why = f"{exc}" if root is exc else f"{exc}; last attempt: {type(root).__name__}: {root}"
        raise ConfigError(
            f"{expected}; no scheduler answered at {address!r} within {CONNECT_TIMEOUT_S:g} s: {why}"
        ) from exc


def _dask(todo: Sequence[Spec], jobs: int, address: str | None) -> Iterable[tuple[Spec, dict]]:
    try:
        from distributed import Client
        from distributed import as_completed as dask_completed
    except ImportError as exc:
        raise ConfigError("--backend dask needs dask.distributed: pip install 'viscobal[dask]'") from exc
    with contextlib.ExitStack() as stack:
        if address is None:
            client = stack.enter_context(Client(stack.enter_context(local_dask_cluster(jobs))))
        else:
            client = stack.enter_context(_connect(address))
        futures = client.map(execute, list(todo), key=[f"viscobal-{spec.run_id}" for spec in todo])
        specs = {future.key: spec for future, spec in zip(futures, todo, strict=False)}
        for future in dask_completed(futures):
            yield specs[future.key], future.result()


@contextlib.contextmanager
def _interrupt_on_signals() -> Iterator[None]:
    """While a sweep runs, SIGINT and SIGTERM raise ``Interrupted`` in the main thread.

    The exception unwinds through the backends' clean-up (queued runs cancelled, the pool shut
    down once its running runs end, the Dask client and cluster closed, temporary files removed).
    The first signal puts back the default actions, so a second one ends the process at once (its
    pool workers still end with it). The previous handlers are restored when the sweep ends.
    Outside the main thread, where Python cannot set handlers, nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        raise Interrupted(signum)

    previous = {signum: signal.signal(signum, interrupt) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def run_grid(
    specs: Sequence[Spec],
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    on_result: Callable[[Spec], None] | None = None,
) -> Sweep:
    """Execute every spec without a valid cache entry, then write ``results.csv``.

    Args:
        specs: the runs, in the order of ``results.csv``.
        out_dir: output directory (``runs/`` cache and ``results.csv``).
        jobs: worker processes (default: the machine's CPU count).
        backend: "local" or "dask".
        address: a Dask scheduler address (tcp://HOST:PORT); None starts a local cluster.
        progress: print a progress bar on stderr.
        on_result: called after each run is cached (tests use it to interrupt a sweep).

    Returns:
        The rows of ``results.csv`` and how many runs were executed, reused or found invalid.

    Raises:
        ConfigError: unknown backend, jobs < 1, an address with the local backend, or an
            unreachable address.
        Interrupted: SIGINT or SIGTERM arrived; finished runs are cached, ``results.csv`` is not written.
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
    rows: dict[Spec, dict] = {}
    invalid: Counter[str] = Counter()
    for spec in specs:
        try:
            rows[spec] = read_run(out_dir, spec)[0]
        except FileNotFoundError:
            pass
        except CacheError as exc:
            invalid[exc.reason] += 1
    reused = len(rows)
    todo = [spec for spec in specs if spec not in rows]
    bar = _Progress(len(specs), reused, progress)
    with _interrupt_on_signals():
        stream = _local(todo, jobs) if backend == "local" else _dask(todo, jobs, address)
        with contextlib.closing(stream):  # shut the pool down now, not when the generator is collected
            try:
                for spec, result in stream:
                    rows[spec] = write_run(out_dir, spec, result)
                    bar.advance(spec.run_id)
                    if on_result is not None:
                        on_result(spec)
            finally:
                bar.close()
    ordered = [rows[spec] for spec in specs]
    write_results_csv(out_dir / "results.csv", ordered)
    return Sweep(ordered, executed=len(todo), reused=reused, invalid=dict(invalid))
