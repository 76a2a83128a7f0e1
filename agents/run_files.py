"""The file names of a training run directory, in one place.

``viscobal train`` writes a run directory (layout in ``train.run``) and its checkpoints
(``train.callbacks.RunCheckpointCallback``), the validated deployment copies a policy into
``deployed/`` (``train.validated_deployment``), and ``agents.loader`` reads any of them back. All
of them name the files here, in the lowest layer that both the writers (``train``) and the
reader (``agents``) may import.
"""

from __future__ import annotations

import re
from pathlib import Path

CARD_FILE = "card.json"  # what was run and how (train.run.write_card)
MODEL_FILE = "model.zip"  # the SB3 model at the end of the latest segment
VECNORMALIZE_FILE = "vecnormalize.pkl"  # its VecNormalize statistics, when the entry normalises
CHECKPOINTS_DIR = "checkpoints"
#: The checkpoints are SB3's ``CheckpointCallback`` files with this ``name_prefix``:
#: <prefix>_<N>_steps.zip, <prefix>_vecnormalize_<N>_steps.pkl, <prefix>_replay_buffer_<N>_steps.pkl.
CHECKPOINT_PREFIX = "model"
_CHECKPOINT_MODEL = re.compile(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip")


def checkpoint_files(directory: str | Path, steps: int) -> tuple[Path, Path, Path]:
    """The (model, VecNormalize statistics, replay buffer) files of the checkpoint at ``steps`` in ``directory``."""
    directory = Path(directory)
    return (
        directory / f"{CHECKPOINT_PREFIX}_{steps}_steps.zip",
        directory / f"{CHECKPOINT_PREFIX}_vecnormalize_{steps}_steps.pkl",
        directory / f"{CHECKPOINT_PREFIX}_replay_buffer_{steps}_steps.pkl",
    )


def checkpoint_steps(path: str | Path) -> int:
    """N of a checkpoint file ``<prefix>_[<kind>_]<N>_steps.<ext>``."""
    return int(Path(path).name.rsplit("_steps", 1)[0].rsplit("_", 1)[1])


def statistics_file(model: str | Path) -> Path:
    """The VecNormalize statistics beside a model file: its checkpoint's, or ``VECNORMALIZE_FILE``."""
    model = Path(model)
    checkpoint = _CHECKPOINT_MODEL.fullmatch(model.name)
    if checkpoint is None:
        return model.parent / VECNORMALIZE_FILE
    return checkpoint_files(model.parent, int(checkpoint.group(1)))[1]
