"""Checkpoints of learned simulators: the state_dict, config, state shape, history and split of a ``FitResult`` in
one torch file, loaded with ``weights_only=True`` (no pickles). A model kind ``name`` is the ``LearnedMDP``
subclass registered under it (``core.MODEL_KINDS``), defined in ``dbsope.ope.<name>``.
"""

from __future__ import annotations

import importlib
import io
from pathlib import Path
from typing import Any

import torch

from dbsope.io import atomic_write_bytes
from dbsope.ope.learned_model.core import MODEL_KINDS, LearnedMDP, config_from_dict, config_to_dict
from dbsope.ope.learned_model.training import FitResult, TrainingHistory

CHECKPOINT_FORMAT = "dbsope.learned_mdp/1"


def save_checkpoint(result: FitResult, path: str | Path) -> Path:
    """Atomically write the model's state_dict, config, state shape, history and split (plain types only)."""
    m = result.model
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model": m.model_name,
        "config": config_to_dict(m.config),
        "state_shape": list(m.state_shape),
        "state_dict": m.state_dict(),
        "history": result.history.to_dict(),
        "best_step": int(result.best_step),
        "train_episodes": torch.as_tensor(result.train_episodes),
        "heldout_episodes": torch.as_tensor(result.heldout_episodes),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path) -> FitResult:
    """Load a checkpoint written by ``save_checkpoint`` with ``torch.load(weights_only=True)`` (no pickles)."""
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: format {payload.get('format')!r} is not {CHECKPOINT_FORMAT!r}")
    model = build_model(payload["model"], payload["config"], tuple(payload["state_shape"]))
    model.load_state_dict(payload["state_dict"])
    model.eval()
    return FitResult(
        model,
        TrainingHistory.from_dict(payload["history"]),
        int(payload["best_step"]),
        payload["train_episodes"].numpy(),
        payload["heldout_episodes"].numpy(),
    )


def build_model(name: str, config: dict[str, Any], state_shape: tuple[int, ...]) -> LearnedMDP:
    """An untrained model of kind ``name`` (e.g. 'dlmdp', 'feedforward') from a config dict (weights to be loaded);
    the kind's module ``dbsope.ope.<name>`` is imported if it has not been yet."""
    if name not in MODEL_KINDS and name.isidentifier():
        try:
            importlib.import_module(f"dbsope.ope.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"dbsope.ope.{name}":
                raise
    if name not in MODEL_KINDS:
        raise ValueError(f"model must be one of {sorted(MODEL_KINDS)}, got {name!r}")
    cls = MODEL_KINDS[name]
    return cls(config_from_dict(cls.config_class, config), state_shape, torch.Generator().manual_seed(0))
