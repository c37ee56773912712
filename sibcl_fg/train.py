"""``sibcl-fg train``: the command's entry point, :func:`train`.

It sets up the process (device and, under ``torchrun``, the process group:
``sibcl_fg.runtime``) and runs :class:`sibcl_fg.training.Trainer`, which describes the files a
run writes, resume and scale-out. The config dataclasses live in
:mod:`sibcl_fg.training.config`; they are re-exported here for the scripts and configs that
name ``sibcl_fg.train.TrainConfig``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sibcl_fg.runtime import setup_distributed
from sibcl_fg.training import (
    LossModule,
    ModelFactory,
    TrainConfig,
    Trainer,
    load_train_config,
    split_dataset_config,
)


def train(
    cfg: TrainConfig,
    out_dir: str | Path,
    resume: bool = False,
    model_factory: ModelFactory | None = None,
    progress: bool = True,
    force: bool = False,
) -> dict[str, Any]:
    """Train (or resume) into ``out_dir``; returns the summary dict ``{"step", "epoch",
    "best_val", "best_metric", "stopped", "last", "best", "out_dir", "world_size", "time_s"}``.

    Without ``resume``, an ``out_dir`` that already holds a run (``last.pt``, ``best.pt`` or
    ``log.jsonl``) raises ``OutputError`` before anything is read or written; ``force``
    removes those files instead (when the new run starts writing).

    ``model_factory`` builds the model from ``cfg.model`` (default ``SIBCLModel``); the model
    must provide ``forward(batch) -> dict`` with ``"pose"`` and ``loss(batch, pred) -> dict``
    with a differentiable ``"total"``.
    """
    ctx = setup_distributed(cfg.device)
    try:
        trainer = Trainer(cfg, out_dir, ctx, resume=resume, force=force,
                          model_factory=model_factory, progress=progress)  # fmt: skip
        return trainer.fit()
    finally:
        ctx.close()


# the names scripts and tests take from the command module (the rest: sibcl_fg.training)
__all__ = ["LossModule", "TrainConfig", "load_train_config", "split_dataset_config", "train"]
