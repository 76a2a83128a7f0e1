"""Sweep robustness: cache validation, file modes, process clean-up, the Dask cluster, --out checks."""

import filecmp
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest

import eval.reproduce as reproduce_module
import eval.runner as runner
import viscobal_env
from controllers.registry import GAIN_FILE
from eval.grid import RunSpec
from eval.runner import CacheError, cache_path, read_run, run_grid
from viscobal.cli import main
from viscobal_env.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SPECS = [
    RunSpec("soft", "tsid-flex-k", 2, 0, 0.3),
    RunSpec("medium-noisy", "tsid-adm", 3, 1, 0.3),
    RunSpec("stiff-noisy", "adm-ctrl", 0, 2, 0.3),
    RunSpec("soft", "tsid-rigid", 6, 0, 0.3),
    RunSpec("stiff", "tsid-rigid", 0, 0, 0.3),
    RunSpec("medium", "tsid-flex-k", 0, 0, 0.3),
    RunSpec("soft-noisy", "tsid-adm", 1, 3, 0.3),
    RunSpec("medium", "adm-ctrl", 0, 0, 0.3),
]


def _members(path):
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def test_rerun_recomputes_damaged_entries_and_matches_a_clean_run(tmp_path, monkeypatch):
    clean = run_grid(SPECS, tmp_path / "clean", jobs=1, progress=False)
    assert (clean.executed, clean.reused, clean.invalid) == (len(SPECS), 0, {})

    out = tmp_path / "damaged"
    done = []

    def interrupt(spec):  # the sweep is killed after 7 of 8 runs
        done.append(spec)
        if len(done) == 7:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_grid(SPECS, out, jobs=1, progress=False, on_result=interrupt)
    assert not (out / "results.csv").exists()
    paths = [cache_path(out, spec) for spec in SPECS]
    assert [p.exists() for p in paths] == [True] * 7 + [False]

    with monkeypatch.context() as patch:  # SPECS[4] is rewritten by an older version of the code
        patch.setattr(runner, "code_version", lambda: "0.0.1+gains.0000000000000000+src.0000000000000000")
        assert run_grid([SPECS[4]], out, jobs=1, progress=False).invalid == {runner.VERSION_MISMATCH: 1}
    data = paths[0].read_bytes()
    paths[0].write_bytes(data[: len(data) // 2])  # truncated
    paths[1].write_bytes(b"")  # empty
    shutil.copyfile(paths[3], paths[2])  # another run's valid entry copied over this one
    members = _members(paths[5])  # a well-formed entry whose row was edited
    row = json.loads(str(members["row"]))
    row["stable"] = not row["stable"]
    members["row"] = json.dumps(row)
    np.savez_compressed(paths[5], **members)
    members = _members(paths[6])  # an entry written before entries had metadata
    del members["meta"]
    np.savez_compressed(paths[6], **members)

    expected = {
        0: runner.UNREADABLE, 1: runner.UNREADABLE, 2: runner.SPEC_MISMATCH, 4: runner.VERSION_MISMATCH,
        5: runner.CHECKSUM_MISMATCH, 6: runner.NO_META,
    }  # fmt: skip
    for i, reason in expected.items():
        with pytest.raises(CacheError, match=reason) as caught:
            read_run(out, SPECS[i])
        assert caught.value.reason == reason
    with pytest.raises(CacheError, match=r"expected spec \{'scenario': 'stiff-noisy'.*found \{'scenario': 'soft'"):
        read_run(out, SPECS[2])
    assert read_run(out, SPECS[3])[0]["controller"] == "tsid-rigid"

    resumed = run_grid(SPECS, out, jobs=2, progress=False)
    assert (resumed.executed, resumed.reused) == (7, 1)  # all but SPECS[3]
    assert resumed.invalid == {
        runner.UNREADABLE: 2, runner.SPEC_MISMATCH: 1, runner.VERSION_MISMATCH: 1, runner.CHECKSUM_MISMATCH: 1,
        runner.NO_META: 1,
    }  # fmt: skip
    assert resumed.rows == clean.rows
    assert filecmp.cmp(tmp_path / "clean" / "results.csv", out / "results.csv", shallow=False)
    assert sorted(p.name for p in (out / "runs").iterdir()) == sorted(p.name for p in paths)  # no temp files
    again = run_grid(SPECS, out, jobs=1, progress=False)
    assert (again.executed, again.reused, again.invalid) == (0, len(SPECS), {})
    assert filecmp.cmp(tmp_path / "clean" / "results.csv", out / "results.csv", shallow=False)


def test_code_version_covers_package_version_gain_file_and_sources(tmp_path, monkeypatch):
    # computed afresh here: other tests ran under an earlier value if the sources were edited since
    runner.code_version.cache_clear()
    try:
        base = runner.code_version()
        assert base.startswith(f"{viscobal_env.__version__}+gains.") and "+src." in base
        assert runner.code_version() is base  # once per process
        runner.code_version.cache_clear()
        assert runner.code_version() == base  # deterministic
        gains = tmp_path / "gains.json"
        gains.write_bytes(GAIN_FILE.read_bytes() + b"\n")
        monkeypatch.setattr(runner, "GAIN_FILE", gains)
        runner.code_version.cache_clear()
        other_gains = runner.code_version()
        assert other_gains.split("+src.")[1] == base.split("+src.")[1] and other_gains != base
        monkeypatch.undo()

        sources = tmp_path / "controllers"  # the same package with one edited module
        shutil.copytree(Path(runner.controllers.__file__).parent, sources, ignore=shutil.ignore_patterns("__pycache__"))
        (sources / "base.py").write_bytes((sources / "base.py").read_bytes() + b"# edited\n")
        monkeypatch.setattr(runner.controllers, "__file__", str(sources / "__init__.py"))
        runner.code_version.cache_clear()
        other_source = runner.code_version()
        assert other_source.split("+src.")[0] == base.split("+src.")[0] and other_source != base
        monkeypatch.undo()

        monkeypatch.setattr(viscobal_env, "__version__", "9.9.9")
        runner.code_version.cache_clear()
        assert runner.code_version() == "9.9.9+" + base.split("+", 1)[1]
    finally:
        monkeypatch.undo()
        runner.code_version.cache_clear()


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600)], ids=["umask022", "umask077"])
def test_written_files_honour_the_umask(tmp_path, monkeypatch, umask, mode):
    monkeypatch.setattr(reproduce_module, "build_grid", lambda seeds, quick, gain_scale: SPECS[:1])
    previous = os.umask(umask)
    try:
        result = reproduce_module.reproduce(tmp_path, jobs=1, progress=False)
    finally:
        os.umask(previous)
    written = [
        tmp_path / "results.csv",
        tmp_path / "REPORT.md",
        tmp_path / "timing.json",
        cache_path(tmp_path, SPECS[0]),
    ]
    assert {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in written} == {p.name: oct(mode) for p in written}
    assert result["new_runs"] == 1 and result["reused"] == 0


def test_report_header_counts_executed_and_reused_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce_module, "build_grid", lambda seeds, quick, gain_scale: SPECS[:3])
    first = reproduce_module.reproduce(tmp_path, jobs=1, progress=False)
    assert (
        "executed all 3 runs (" in first["report"].read_text()
        and "none came from the cache" in first["report"].read_text()
    )
    cache_path(tmp_path, SPECS[1]).write_bytes(b"")
    second = reproduce_module.reproduce(tmp_path, jobs=1, progress=False)
    text = second["report"].read_text()
    assert "executed 1 of the 3 runs (" in text and "the other 2 came from the cache." in text
    assert "It recomputed 1 invalid cache entry (1 unreadable)." in text
    assert (second["new_runs"], second["reused"], second["invalid"]) == (1, 2, {runner.UNREADABLE: 1})
    assert json.loads((tmp_path / "timing.json").read_text())["invalid"] == {runner.UNREADABLE: 1}
    third = reproduce_module.reproduce(tmp_path, jobs=1, progress=False)
    assert (
        "executed no run (" in third["report"].read_text()
        and "all 3 came from the cache." in third["report"].read_text()
    )


def test_invalid_entries_a_figure_would_read_outside_the_grid_are_removed(tmp_path, monkeypatch):
    monkeypatch.setattr(reproduce_module, "build_grid", lambda seeds, quick, gain_scale: SPECS[:1])
    stale = cache_path(tmp_path, RunSpec("soft", "tsid-flex-k", 2, 0))  # drawn in figure 3, not in this grid
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"not an npz file")
    result = reproduce_module.reproduce(tmp_path, jobs=1, progress=False)
    assert not stale.exists()
    assert any(m.startswith("figure3.png (runs not in the results") for m in result["missing"])


def test_unwritable_out_is_a_config_error_before_any_run(tmp_path, monkeypatch, capsys):
    def no_runs(*args, **kwargs):
        raise AssertionError("a run started before --out was checked")

    monkeypatch.setattr(reproduce_module, "run_grid", no_runs)
    with pytest.raises(ConfigError, match=r"--out must be a directory .*/proc/forbidden.*No such file or directory"):
        reproduce_module.reproduce("/proc/forbidden")
    a_file = tmp_path / "file"
    a_file.write_text("")
    with pytest.raises(ConfigError, match=r"--out must be a directory .*file/out is not: .*Not a directory"):
        reproduce_module.reproduce(a_file / "out")
    assert main(["reproduce", "--quick", "--out", "/proc/forbidden"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("viscobal reproduce: error: --out") and "Traceback" not in err


def _start_sweep(out: Path, err: Path) -> tuple[subprocess.Popen, list[psutil.Process]]:
    """Start ``viscobal reproduce --quick --jobs 2``; return it and its pool workers once a run is cached."""
    with err.open("w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "viscobal.cli", "reproduce", "--quick", "--out", str(out), "--jobs", "2"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr,
        )  # fmt: skip
    parent, deadline = psutil.Process(proc.pid), time.monotonic() + 120
    while len(parent.children()) < 2 or not list((out / "runs").glob("*.npz")):
        assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
        time.sleep(0.05)
    return proc, parent.children()


def test_sigkill_of_a_sweep_ends_its_pool_workers(tmp_path):
    proc, workers = _start_sweep(tmp_path / "out", tmp_path / "stderr")
    proc.kill()
    assert proc.wait(timeout=10) == -signal.SIGKILL
    _, alive = psutil.wait_procs(workers, timeout=5)
    for process in alive:
        process.kill()
    assert not alive, f"workers {[p.pid for p in alive]} outlived their parent"


def test_sigterm_stops_a_sweep_cleanly(tmp_path):
    out, err = tmp_path / "out", tmp_path / "stderr"
    proc, workers = _start_sweep(out, err)
    proc.terminate()
    assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    _, alive = psutil.wait_procs(workers, timeout=5)
    assert not alive
    text = err.read_text()
    assert "viscobal reproduce: stopped by SIGTERM; finished runs are cached in" in text and "Traceback" not in text
    entries = sorted((out / "runs").iterdir())
    assert entries and all(p.suffix == ".npz" and not p.name.startswith(".") for p in entries)  # no temp files
    assert not (out / "results.csv").exists()


def test_local_dask_cluster_is_private_loopback_and_has_no_dashboard():
    pytest.importorskip("distributed")
    pytest.importorskip("cryptography")
    from distributed import Client
    from distributed.security import Security

    with runner.local_dask_cluster(1) as cluster, Client(cluster) as client:
        assert client.submit(sum, [40, 2]).result() == 42  # this process holds the credentials
        scheduler = cluster.scheduler
        assert scheduler.address.startswith("tls://127.0.0.1:")
        assert all(address.startswith("tls://127.0.0.1:") for address in scheduler.workers)
        processes = [psutil.Process(), *psutil.Process().children(recursive=True)]
        listening = [c.laddr for p in processes for c in p.net_connections("inet") if c.status == "LISTEN"]
        assert listening and all(ip == "127.0.0.1" and port != 8787 for ip, port in listening)
        # scheduler and workers always start an HTTP server: it must serve nothing
        http_ports = [int(cluster.dashboard_link.split(":")[2].split("/")[0])]
        http_ports += [ws.services["dashboard"] for ws in scheduler.workers.values()]
        for port in http_ports:  # no routes: no Bokeh dashboard, no info, json, metrics or health pages
            for page in ("/status", "/info/main/workers.html", "/json/identity.json", "/metrics", "/health"):
                with pytest.raises(urllib.error.HTTPError, match="404"):
                    urllib.request.urlopen(f"http://127.0.0.1:{port}{page}", timeout=5)
        plain = scheduler.address.replace("tls://", "tcp://")
        for address, security in ((plain, None), (scheduler.address, Security.temporary())):
            with pytest.raises(OSError):  # no TLS, or TLS with credentials of its own: refused
                Client(address, security=security, timeout=3)


def test_unreachable_dask_address_is_a_config_error(tmp_path, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(runner, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{sock.getsockname()[1]}"
    start = time.monotonic()
    with pytest.raises(ConfigError) as caught:
        run_grid(SPECS[:1], tmp_path, backend="dask", address=address, progress=False)
    assert time.monotonic() - start < 8
    message = str(caught.value)
    assert message.startswith("--address must be tcp://HOST:PORT of a running Dask scheduler; ")
    assert f"no scheduler answered at {address!r} within 1 s: Timed out trying to connect" in message
    assert "; last attempt: " in message  # refused, or timed out on a loaded machine
    with pytest.raises(ConfigError, match=r"--address must be tcp://HOST:PORT .*, got 'nonsense': missing port"):
        run_grid(SPECS[:1], tmp_path, backend="dask", address="nonsense", progress=False)
