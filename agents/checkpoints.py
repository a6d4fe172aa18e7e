"""The checkpoints of a training run: ``out/checkpoints/model_STEPS_steps.zip``, written, found and read.

Names follow Stable-Baselines3's ``CheckpointCallback``, with an off-policy model's replay
buffer beside its checkpoint as ``model_replay_buffer_STEPS_steps.pkl``.  A checkpoint is
written only at a rollout start, where its step count is exactly what its weights were trained
on (`rollout_checkpoints`).
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import Any

from coalenv.atomic import save_model, save_replay_buffer
from coalenv.errors import CheckpointError

CHECKPOINT_PREFIX = "model"


def checkpoints(out: Path) -> list[Path]:
    """The checkpoints in ``out/checkpoints``, newest (most steps) first."""
    found = []
    for p in (Path(out) / "checkpoints").glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"):
        m = re.fullmatch(rf"{CHECKPOINT_PREFIX}_(\d+)_steps\.zip", p.name)
        if m:
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found, reverse=True)]


def latest_checkpoint(out: Path) -> Path | None:
    found = checkpoints(out)
    return found[0] if found else None


def replay_buffer_path(ckpt: Path) -> Path:
    """The replay buffer saved with ``ckpt`` (Stable-Baselines3's CheckpointCallback name)."""
    steps = re.search(r"_(\d+)_steps", ckpt.name).group(1)
    return ckpt.with_name(f"{CHECKPOINT_PREFIX}_replay_buffer_{steps}_steps.pkl")


def checkpoint_steps(ckpt: Path) -> int:
    """``num_timesteps`` stored in a checkpoint; `CheckpointError` naming the file when it cannot be read.

    Read with Stable-Baselines3's own reader of its archives (`load_from_zip_file`).
    """
    import pickle

    from stable_baselines3.common.save_util import load_from_zip_file

    try:
        data, _, _ = load_from_zip_file(ckpt, device="cpu")
        steps = (data or {})["num_timesteps"]
    # a damaged archive fails in zip, json or torch code (SB3 turns a bad zip into ValueError)
    except (OSError, EOFError, KeyError, ValueError, RuntimeError, pickle.UnpicklingError, zlib.error) as exc:
        raise CheckpointError(f"{ckpt}: not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise CheckpointError(f"{ckpt}: num_timesteps: expected an integer >= 0 but found {steps!r}")
    return steps


def save_checkpoint(model: Any, out: Path) -> Path:
    """``out/checkpoints/model_STEPS_steps.zip``, each file written whole. An off-policy model's
    replay buffer is written first, so that a checkpoint zip never lacks the buffer saved with it."""
    path = Path(out) / "checkpoints" / f"{CHECKPOINT_PREFIX}_{model.num_timesteps}_steps.zip"
    if getattr(model, "replay_buffer", None) is not None:
        save_replay_buffer(model, replay_buffer_path(path))
    save_model(model, path)
    return path


def rollout_checkpoints(out: Path, every: int):
    """Checkpoints at rollout starts: the first one at or past each multiple of ``every`` steps.

    There, and only there, a model's ``num_timesteps`` is what its weights were trained on: an
    on-policy model has just trained on every rollout it collected, and an off-policy one holds
    every step in its replay buffer (mid-rollout, an on-policy model has collected steps it never
    trains on, and an off-policy one has counted a step it has not yet stored).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class RolloutCheckpoints(BaseCallback):
        def _next(self) -> int:
            return (self.model.num_timesteps // every + 1) * every

        def _on_training_start(self) -> None:
            self.due = self._next()

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps >= self.due:
                save_checkpoint(self.model, out)
                self.due = self._next()

        def _on_step(self) -> bool:
            return True

    return RolloutCheckpoints()
