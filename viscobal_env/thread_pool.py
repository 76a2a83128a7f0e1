"""When the batched env may step its robots on several threads (``env_kernels.env_batch_step_threaded``).

The threaded step runs on numba's thread pool. Its size is fixed when the pool starts:
``NUMBA_NUM_THREADS``, by default the machine's CPU count. Its threading layer is numba's choice
(TBB if installed, else OpenMP, else numba's own "workqueue"); on Linux without TBB that is GNU
OpenMP, whose pool does not survive ``fork()``: numba terminates a forked child that runs a
threaded kernel after its parent ran one ("fork() called from a process already using GNU
OpenMP"). So the pool is used only by the process that first used it (``pool_usable``): a batch
in a process forked from it (a ``fork`` multiprocessing pool, a forked SubprocVecEnv worker)
steps on its calling thread instead, with the same results, and says so once.
"""

from __future__ import annotations

import importlib
import os
import warnings
from functools import cache

from numba.core import config as numba_config

_pool_pid: int | None = None  # the process that started using the pool (None: none yet)
_warned_pid: int | None = None


def pool_size() -> int:
    """The number of threads of numba's pool (``NUMBA_NUM_THREADS``)."""
    return int(numba_config.NUMBA_NUM_THREADS)


#: numba's threading layers that hand work over in microseconds, by the module that runs each.
_FAST_LAYERS = {"tbb": "numba.np.ufunc.tbbpool", "omp": "numba.np.ufunc.omppool"}


@cache
def fast_layer_available() -> bool:
    """True if numba's pool will run on TBB or OpenMP, not on its own "workqueue" layer.

    Workqueue's hand-off costs more than the physics it shares (docs/performance.md: 8 robots
    took 23 us per robot step on 2 threads against 6 on one), so threads are worth it only on
    the other two. Follows numba's choice: ``NUMBA_THREADING_LAYER`` (a layer's name, or "safe"
    / "forksafe" for TBB only, "threadsafe" / "default" for TBB or OpenMP) and which layers load.
    """
    layer = numba_config.THREADING_LAYER
    if layer in _FAST_LAYERS:
        candidates = [layer]
    elif layer in ("safe", "forksafe"):
        candidates = ["tbb"]
    elif layer in ("default", "threadsafe"):
        candidates = [name for name in numba_config.THREADING_LAYER_PRIORITY if name in _FAST_LAYERS]
    else:  # "workqueue"
        return False
    for name in candidates:
        try:
            importlib.import_module(_FAST_LAYERS[name])
        except ImportError:  # its library (libtbb, libgomp) is not installed
            continue
        return True
    return False


def pool_usable() -> bool:
    """True if this process may run a threaded kernel: it is the first to, or the one that did.

    False (with a ``RuntimeWarning``, once per process) in a process forked from the one that
    started the pool.
    """
    global _pool_pid, _warned_pid
    pid = os.getpid()
    if _pool_pid is None:
        _pool_pid = pid
    if _pool_pid == pid:
        return True
    if _warned_pid != pid:
        _warned_pid = pid
        warnings.warn(
            f"process {pid} was forked from process {_pool_pid}, which runs batched envs on numba's thread "
            "pool; a forked process cannot use that pool, so its batched envs step on one thread (same "
            "results, slower). Start worker processes with 'spawn' or 'forkserver' to use threads in them.",
            RuntimeWarning,
            stacklevel=3,
        )
    return False
