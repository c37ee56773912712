"""Training: the config dataclasses (:mod:`.config`), the run folder's files and guards
(:mod:`.run_folder`) and the loop as one object, :class:`Trainer` (:mod:`.trainer`).

``sibcl_fg.train.train`` is the command's entry point: it sets up the process
(``sibcl_fg.runtime``) and runs ``Trainer(cfg, out_dir, ctx).fit()``.
"""

from sibcl_fg.training.config import (
    DataConfig,
    OptimConfig,
    TrainConfig,
    load_train_config,
    split_dataset_config,
)
from sibcl_fg.training.run_folder import RUN_FILES
from sibcl_fg.training.trainer import LossModule, ModelFactory, Trainer, seed_everything

__all__ = [
    "RUN_FILES",
    "DataConfig",
    "LossModule",
    "ModelFactory",
    "OptimConfig",
    "TrainConfig",
    "Trainer",
    "load_train_config",
    "seed_everything",
    "split_dataset_config",
]
