"""Hyperparameter files in rl-baselines3-zoo's YAML format, read the way rl_zoo3 2.9 reads them.

A file maps env ids to entries (YAML anchors share blocks); the entry of the env id is used, or
the ``default`` entry if the id has none (rl_zoo3's rule). Entry keys, as in the zoo
(``rl_zoo3.exp_manager.ExperimentManager._preprocess_hyperparams``):

- ``n_timesteps`` (required) and ``n_envs`` (default 1);
- ``policy``: an SB3 policy name, or a dotted path to a policy class;
- ``normalize``: false, true (observations and returns), or a dict of ``VecNormalize``
  arguments (a dict literal in a string is evaluated); ``gamma`` is passed to ``VecNormalize``;
- ``learning_rate``, ``clip_range``, ``clip_range_vf``: a number, or ``lin_<x>`` for a linear
  decay from x to 0 over training;
- ``policy_kwargs``, ``replay_buffer_kwargs``, ``monitor_kwargs``: dicts, or strings evaluated
  as Python with ``nn`` (torch.nn) and ``th`` (torch) in scope, as the zoo does (so a file is
  code: use files you trust);
- ``env_kwargs``: env keyword arguments (replaced as a whole by ``--env-kwargs``, as in the zoo);
- ``env_wrapper``: a dotted path of a ``gym.Wrapper``, or a list of paths / {path: kwargs};
- ``callback``: a dotted path of an SB3 ``BaseCallback``, or a list of paths / {path: kwargs}
  (e.g. ``train.callbacks.ResidualWarmStart``), built anew for each run and run before
  ``viscobal train``'s own evaluation and checkpoint callbacks;
- ``train_freq`` as a list becomes a tuple;
- every other key is an argument of the algorithm's constructor (checked against its signature).

The zoo's ``frame_stack`` and ``vec_env_wrapper`` keys are not supported here and
raise ``ConfigError``. The shipped files are ``train/hyperparams/{ppo,sac}.yml``.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import importlib
import inspect
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from viscobal_env import ENV_ID, RESIDUAL_ENV_ID
from viscobal_env.errors import ConfigError

#: Keys of the zoo's format that ``viscobal train`` does not implement.
UNSUPPORTED_KEYS = ("frame_stack", "vec_env_wrapper")
_SCHEDULE_KEYS = ("learning_rate", "clip_range", "clip_range_vf")
_PYTHON_KEYS = ("policy_kwargs", "replay_buffer_kwargs", "monitor_kwargs")


@dataclass(frozen=True)
class Algorithm:
    """One ``viscobal train`` algorithm: its SB3 class, the env it trains in, its shipped file."""

    name: str
    sb3_class: str
    env_id: str
    hyperparams_file: str

    def sb3(self) -> type:
        """The Stable-Baselines3 class (``stable_baselines3.PPO`` or ``SAC``)."""
        import stable_baselines3

        return getattr(stable_baselines3, self.sb3_class)


ALGORITHMS: dict[str, Algorithm] = {
    "ppo": Algorithm("ppo", "PPO", ENV_ID, "ppo.yml"),
    "sac": Algorithm("sac", "SAC", ENV_ID, "sac.yml"),
    "residual-ppo": Algorithm("residual-ppo", "PPO", RESIDUAL_ENV_ID, "ppo.yml"),
}


def shipped_file(algorithm: Algorithm) -> Path:
    """The hyperparameter file shipped for ``algorithm`` (``train/hyperparams/<algo>.yml``)."""
    return Path(str(resources.files("train") / "hyperparams" / algorithm.hyperparams_file))


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


@dataclass
class Hyperparams:
    """One env's entry of a hyperparameter file, resolved for SB3.

    Attributes:
        path: the file read; ``sha256`` its digest.
        entry: the entry as written (anchors merged) with the overrides applied, JSON-serialisable:
            what a card records and what reproduces the run.
        n_envs, n_timesteps: from the entry.
        normalize: ``VecNormalize`` keyword arguments, or None for no normalisation.
        env_kwargs: the entry's ``env_kwargs`` ({} if none).
        monitor_kwargs: keyword arguments of SB3's ``Monitor``.
        env_wrapper: a callable env -> wrapped env, or None.
        callbacks: the entry's ``callback`` as (class, kwargs) pairs; ``make_callbacks`` builds them.
        model_kwargs: the algorithm's constructor arguments, ``policy`` included.
    """

    path: Path
    sha256: str
    entry: dict[str, Any]
    n_envs: int
    n_timesteps: int
    normalize: dict[str, Any] | None
    env_kwargs: dict[str, Any]
    monitor_kwargs: dict[str, Any]
    env_wrapper: Callable | None
    callbacks: tuple[tuple[type, dict[str, Any]], ...]
    model_kwargs: dict[str, Any]

    def make_callbacks(self) -> list:
        """New instances of the entry's callbacks, in the file's order."""
        return [callback(**kwargs) for callback, kwargs in self.callbacks]


def _python_value(path: Path, key: str, value):
    """``value``, or the Python expression it spells evaluated with ``nn`` and ``th`` in scope (the zoo's rule)."""
    if not isinstance(value, str):
        return value
    import torch

    try:
        return eval(
            value, {"__builtins__": {}, "dict": dict, "nn": torch.nn, "th": torch}
        )  # the zoo evaluates these strings too
    except Exception as exc:  # any error of the expression is the file's
        raise ConfigError(f"{path}: {key} = {value!r} is not a valid Python expression: {exc}") from None


def _schedule(path: Path, key: str, value):
    """A number, or SB3's ``LinearSchedule`` for the zoo's ``lin_<x>`` (x at the start, 0 at the end)."""
    from stable_baselines3.common.utils import LinearSchedule

    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return value
    if isinstance(value, str) and value.startswith("lin_"):
        try:
            return LinearSchedule(float(value[4:]), 0.0, 1.0)
        except ValueError:
            pass
    raise ConfigError(f"{path}: {key} must be a number or 'lin_<number>', got {value!r}")


def _import(path: Path, key: str, dotted: str):
    module, _, name = dotted.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ConfigError(f"{path}: {key} {dotted!r} cannot be imported: {exc}") from None


def _wrap(env, wrappers: tuple):
    for wrapper, kwargs in wrappers:
        env = wrapper(env, **kwargs)
    return env


def _imported_items(path: Path, key: str, value) -> tuple[tuple[Any, dict[str, Any]], ...]:
    """(imported object, kwargs) pairs of the zoo's list form of ``env_wrapper`` and ``callback``.

    The value is a dotted path, or a list of dotted paths and {path: kwargs}.
    """
    if value is None:
        return ()
    items = value if isinstance(value, list) else [value]
    imported = []
    for item in items:
        if isinstance(item, dict) and len(item) == 1:
            ((dotted, kwargs),) = item.items()
        elif isinstance(item, str):
            dotted, kwargs = item, {}
        else:
            raise ConfigError(f"{path}: {key} items must be dotted paths or {{path: kwargs}}, got {item!r}")
        if kwargs is not None and not isinstance(kwargs, dict):
            raise ConfigError(f"{path}: {key} {dotted!r} needs a mapping of keyword arguments, got {kwargs!r}")
        imported.append((_import(path, key, dotted), dict(kwargs or {})))
    return tuple(imported)


def _env_wrapper(path: Path, value) -> Callable | None:
    """The zoo's ``env_wrapper`` as one picklable callable env -> wrapped env, or None."""
    wrappers = _imported_items(path, "env_wrapper", value)
    return functools.partial(_wrap, wrappers=wrappers) if wrappers else None


def _callbacks(path: Path, value) -> tuple[tuple[type, dict[str, Any]], ...]:
    """The zoo's ``callback`` as (BaseCallback subclass, kwargs) pairs, each built once to check its kwargs."""
    from stable_baselines3.common.callbacks import BaseCallback

    callbacks = _imported_items(path, "callback", value)
    for callback, kwargs in callbacks:
        if not (isinstance(callback, type) and issubclass(callback, BaseCallback)):
            raise ConfigError(f"{path}: callback {callback!r} is not a stable_baselines3 BaseCallback class")
        try:
            callback(**kwargs)
        except TypeError as exc:
            raise ConfigError(f"{path}: callback {callback.__name__} does not take {kwargs!r}: {exc}") from None
    return callbacks


def _check_model_kwargs(path: Path, algorithm: Algorithm, kwargs: dict[str, Any]) -> None:
    accepted = set(inspect.signature(algorithm.sb3().__init__).parameters) - {"self", "env"}
    unknown = sorted(set(kwargs) - accepted)
    if unknown:
        raise ConfigError(
            f"{path}: {unknown} {'is not an argument' if len(unknown) == 1 else 'are not arguments'} of "
            f"{algorithm.sb3_class} (nor a key of the zoo format viscobal supports); valid: {sorted(accepted)}"
        )


def read_entry(path: Path, env_id: str) -> dict[str, Any]:
    """The entry of ``env_id`` in the YAML file ``path`` (or its ``default`` entry), a deep copy."""
    import yaml

    try:
        table = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"--hyperparams: cannot read {str(path)!r}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"--hyperparams: {str(path)!r} is not valid YAML: {exc}") from None
    if not isinstance(table, dict):
        raise ConfigError(f"--hyperparams: {str(path)!r} must map env ids to hyperparameter entries")
    entry = table.get(env_id, table.get("default"))
    if not isinstance(entry, dict):
        raise ConfigError(f"{str(path)!r} has no entry for {env_id!r} (nor a 'default' one); its keys: {sorted(table)}")
    return copy.deepcopy(entry)


def load_hyperparams(
    algorithm: Algorithm, path: Path | None = None, overrides: dict[str, Any] | None = None
) -> Hyperparams:
    """Read and resolve ``algorithm``'s entry of ``path`` (default: the shipped file).

    Args:
        algorithm: one of ``ALGORITHMS``.
        path: a zoo-format YAML file; None for the shipped one.
        overrides: entry keys replaced before resolution (``viscobal train --params``).

    Raises:
        ConfigError: unreadable file, no entry, an unsupported key, a bad value or an argument
            the algorithm does not take, naming the file and the key.
    """
    path = Path(path) if path is not None else shipped_file(algorithm)
    entry = {**read_entry(path, algorithm.env_id), **(overrides or {})}
    raw = dict(entry)
    unsupported = [key for key in UNSUPPORTED_KEYS if key in raw]
    if unsupported:
        raise ConfigError(f"{path}: the zoo key(s) {unsupported} are not supported by viscobal train")
    if "n_timesteps" not in raw or "policy" not in raw:
        raise ConfigError(f"{path}: the entry of {algorithm.env_id!r} needs 'n_timesteps' and 'policy'")
    n_envs = raw.pop("n_envs", 1)
    n_timesteps = raw.pop("n_timesteps")
    for key, value, low in (("n_envs", n_envs, 1), ("n_timesteps", n_timesteps, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < low or value != int(value):
            raise ConfigError(f"{path}: {key} must be an integer >= {low}, got {value!r}")
    normalize = _python_value(path, "normalize", raw.pop("normalize", False))
    if normalize is True:
        normalize = {}
    elif normalize is False:
        normalize = None
    elif not isinstance(normalize, dict):
        raise ConfigError(
            f"{path}: normalize must be true, false or a dict of VecNormalize arguments, got {normalize!r}"
        )
    if normalize is not None and "gamma" in raw:
        normalize = {**normalize, "gamma": raw["gamma"]}  # the zoo's rule: returns discounted like the algorithm's
    for key in _SCHEDULE_KEYS:
        if key in raw:
            raw[key] = _schedule(path, key, raw[key])
    for key in _PYTHON_KEYS:
        if key in raw:
            raw[key] = _python_value(path, key, raw[key])
    if isinstance(raw.get("train_freq"), list):
        raw["train_freq"] = tuple(raw["train_freq"])
    if "." in raw["policy"]:
        raw["policy"] = _import(path, "policy", raw["policy"])
    monitor_kwargs = raw.pop("monitor_kwargs", {})
    env_kwargs = raw.pop("env_kwargs", None) or {}
    env_wrapper = _env_wrapper(path, raw.pop("env_wrapper", None))
    callbacks = _callbacks(path, raw.pop("callback", None))
    _check_model_kwargs(path, algorithm, raw)
    return Hyperparams(
        path=path,
        sha256=sha256_of(path),
        entry=entry,
        n_envs=int(n_envs),
        n_timesteps=int(n_timesteps),
        normalize=normalize,
        env_kwargs=dict(env_kwargs),
        monitor_kwargs=dict(monitor_kwargs),
        env_wrapper=env_wrapper,
        callbacks=callbacks,
        model_kwargs=raw,
    )


def describe(value) -> Any:
    """A JSON-serialisable description of resolved hyperparameters (classes and schedules by name/repr)."""
    if isinstance(value, dict):
        return {str(k): describe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [describe(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, type):
        return f"{value.__module__}.{value.__qualname__}"
    return repr(value)
