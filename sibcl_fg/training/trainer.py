"""The training loop as one object: :class:`Trainer`, Adam on the SIBCL losses.

``Trainer(cfg, out_dir, ctx).fit()`` trains (or, with ``resume=True``, resumes) into
``out_dir`` and writes there:

* ``config.yaml``: the resolved :class:`~sibcl_fg.training.config.TrainConfig` (the one
  ``--resume`` reuses when no ``--config`` is given);
* ``log.jsonl``: one JSON object a line; ``{"kind": "train", "step", "epoch", "loss",
  "rprb", "pab", "beta", "lr", "grad_norm", "skipped", "step_s", "time"}`` every ``log_every``
  optimizer steps (losses averaged over the ranks; ``time`` = seconds since this process
  started, ``step_s`` = seconds of the last step) and ``{"kind": "val", "step", "epoch",
  "score", "best", "metric", "time", "val": metrics_dict}`` after every validation;
* ``last.pt`` every ``checkpoint_every`` steps and at the end, ``best.pt`` whenever the
  validation score improves (lower is better: the median camera position error in metres, or
  the mean validation loss), both written atomically (``sibcl_fg.checkpoint``).

With ``optim.ema_decay`` > 0 the trainer also keeps an exponential moving average of the
weights: validation scores it and ``best.pt`` holds it (as its ``model``, so every reader of a
checkpoint uses it as it is); ``last.pt`` holds the trained weights as ``model`` and the
average as ``extra["ema"]``, so that a resume continues both.

Resume: the model, the optimizer, the step, the epoch and the position in it, the best score
and each rank's RNG state come from ``out_dir/last.pt``; log lines after that step (written
before an interruption) are dropped. The batch order is a pure function of ``(seed, epoch)``
(a ``DistributedSampler``, also in a single process), so a resumed run sees the batches an
uninterrupted run would have seen. ``max_time_s`` ends a run cleanly (with ``last.pt``) before
a session's time limit; run again with ``--resume`` to continue.

Scale-out: with a distributed ``ctx`` (``sibcl_fg.runtime.setup_distributed`` under
``torchrun``) the model is wrapped in ``DistributedDataParallel``, every rank reads its shard
of the training split, validation frames are sharded and gathered, and only rank 0 writes
files. ``batch_size`` is per process.

The order of the set-up steps in :meth:`Trainer.fit` is part of the contract: the model is
built right after seeding with ``cfg.seed``, and each rank's RNG is seeded (or restored from
``last.pt``) once, after every checkpoint read, so that a resumed run draws what an
uninterrupted one would.
"""

from __future__ import annotations

import copy
import logging
import math
import random
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import Dataset, DistributedSampler, Subset
from tqdm import tqdm

from sibcl_fg.checkpoint import (
    load_checkpoint,
    load_state_checked,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from sibcl_fg.config import ConfigError, changed_keys, save_config, to_dict
from sibcl_fg.data.registry import make_dataset, make_loader, set_epoch
from sibcl_fg.data.sample import Sample
from sibcl_fg.errors import CheckpointError
from sibcl_fg.eval.single_frame import metrics_of_records
from sibcl_fg.models import SIBCLModel
from sibcl_fg.runtime import DistContext
from sibcl_fg.solver.search import check_search_fits_crop
from sibcl_fg.training.config import VALIDATION_KEYS, TrainConfig, split_dataset_config
from sibcl_fg.training.run_folder import (
    append_log,
    guard_out_dir,
    resume_config_changes,
    truncate_log,
)
from sibcl_fg.training.validation import (
    drive_medians,
    solver_iterations,
    validation_records,
    validation_score,
)

log = logging.getLogger(__name__)

ModelFactory = Callable[[Any], torch.nn.Module]
"""Builds the model from ``cfg.model``: ``forward(batch) -> dict`` with ``"pose"`` and
``loss(batch, pred) -> dict`` with a differentiable ``"total"``."""


def seed_everything(seed: int) -> None:
    """Seed ``random``, numpy's global RNG and torch (CPU and CUDA)."""
    seed = int(seed) % 2**32
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002
    torch.manual_seed(seed)


class LossModule(torch.nn.Module):
    """``forward(batch) -> model.loss(batch, model(batch))``: forward and loss in one call, so
    DistributedDataParallel sees every parameter the loss uses."""

    def __init__(self, model: torch.nn.Module, amp: str = "off") -> None:
        super().__init__()
        self.model = model
        self.amp = amp

    def forward(self, batch: Any) -> dict[str, torch.Tensor]:
        if self.amp == "bf16":
            device_type = batch.image.device.type
            # the model runs its search, solver and loss in fp32 inside (autocast off there)
            with torch.autocast(device_type=device_type, dtype=torch.bfloat16):
                pred = self.model(batch)
        else:
            pred = self.model(batch)
        return self.model.loss(batch, pred)


def _float(x: Any) -> float | None:
    if x is None:
        return None
    if isinstance(x, torch.Tensor):
        x = x.detach().float().mean().item()
    return float(x)


class Trainer:
    """One training run into ``out_dir`` (see the module docstring); :meth:`fit` runs it.

    Without ``resume``, an ``out_dir`` that already holds a run (``last.pt``, ``best.pt`` or
    ``log.jsonl``) raises ``OutputError`` before anything is read or written; ``force``
    removes those files instead (when the new run starts writing). ``model_factory`` builds
    the model (default ``SIBCLModel``, see :data:`ModelFactory`). ``ctx`` is the process's
    rank, world size and device (``sibcl_fg.runtime.setup_distributed``); the caller closes it.
    """

    train_ds: Dataset
    val_ds: Dataset | None
    model: torch.nn.Module
    net: torch.nn.Module  # the LossModule, DDP-wrapped when distributed
    params: list[torch.nn.Parameter]
    optimizer: torch.optim.Optimizer
    bar: tqdm

    def __init__(
        self,
        cfg: TrainConfig,
        out_dir: str | Path,
        ctx: DistContext,
        *,
        resume: bool = False,
        force: bool = False,
        model_factory: ModelFactory | None = None,
        progress: bool = True,
    ) -> None:
        self.t_start = time.perf_counter()
        self.cfg = cfg
        self.out = Path(out_dir)
        self.ctx = ctx
        self.resume = resume
        self.force = force
        self.model_factory: ModelFactory = model_factory or SIBCLModel
        self.progress = progress
        self.device = ctx.device
        self.rank, self.world = ctx.rank, ctx.world_size
        self.last_path = self.out / "last.pt"
        self.best_path = self.out / "best.pt"
        self.log_path = self.out / "log.jsonl"
        # the run's position: saved in last.pt, restored on resume
        self.step = self.epoch = self.batch_in_epoch = 0
        self.best_val: float | None = None
        # this process's bookkeeping
        self.skipped = 0
        self.last_val_step = -1
        self.stopped = "epochs"
        self.done = False
        self._old_run: list[Path] = []
        self._rng_restored = False
        self._rescore_best = False  # a resume changed how validation scores (load_last)
        self._acc: dict[str, list[float]] = {}
        self._step_t0 = self.t_start
        self.ema: torch.nn.Module | None = None  # the averaged weights (optim.ema_decay > 0)
        self._ema_state: dict[str, torch.Tensor] | None = None  # last.pt's, until start_ema

    # ------------------------------------------------------------------ the contents page
    def fit(self) -> dict[str, Any]:
        """Set up, train until a stop condition, validate and save; returns :meth:`summary`."""
        self.check_before_work()
        self.build_datasets()  # a bad root or split fails before any file is written
        self.build_model()
        self.check_search_fits_crop()  # before a checkpoint's RNG state is restored
        if self.resume:
            self.load_last()
        else:
            self.load_init_weights()
        self.start_ema()
        self.seed_rank()
        self.open_run_folder()
        if self._rescore_best:
            self.rescore_best()
        self.wrap_model()
        if self.reached_max_steps():
            self.stop("max_steps")
        self.train_epochs()
        if self.stopped != "max_time" and self.last_val_step != self.step and self.step > 0:
            self.validate()
        self.save(self.last_path)
        summary = self.summary()
        if self.ctx.is_main:
            log.info("training stopped (%s) at step %d: %s", self.stopped, self.step, summary)
        return summary

    # ------------------------------------------------------------------ set-up
    def check_before_work(self) -> None:
        """Refuse a bad batch size and an output folder holding another run."""
        if self.cfg.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.cfg.batch_size}")
        self._old_run = guard_out_dir(self.out, self.resume, self.force)
        if self.resume and not self.last_path.is_file():
            raise CheckpointError(f"--resume: {self.last_path} not found (nothing to resume)")

    def build_datasets(self) -> None:
        """The training split and, when ``data.val_split`` is set, the validation split."""
        data = self.cfg.data
        self.train_ds = make_dataset(
            data.dataset, split_dataset_config(data, data.train_split, True)
        )
        self.val_ds = None
        if data.val_split:
            vd = split_dataset_config(data, data.val_split, False)
            if self.cfg.val_max_frames is not None and data.dataset == "kitti":
                vd["max_frames"] = int(self.cfg.val_max_frames)
            self.val_ds = make_dataset(data.dataset, vd)

    def check_search_fits_crop(self) -> None:
        """Refuse a search window wider than the satellite crop before any file is written:
        the crop's metres per pixel are the dataset's, read from the first training sample.
        Only SIBCLModel searches (another ``model_factory``'s model may ignore the setting)."""
        model = self.cfg.model
        if not isinstance(self.model, SIBCLModel) or model.mode != "search" or not self.train_ds:
            return
        gamma = self.train_ds[0].sat_proj.gamma
        check_search_fits_crop(model.search, self.cfg.data.sample.sat_size_px, float(gamma.min()))

    def build_model(self) -> None:
        """The model (same initial weights on every rank) and its Adam optimizer."""
        seed_everything(self.cfg.seed)
        self.model = self.model_factory(self.cfg.model).to(self.device)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        opt = self.cfg.optim
        self.optimizer = torch.optim.Adam(
            self.params, lr=opt.lr, betas=tuple(opt.betas), weight_decay=opt.weight_decay
        )

    def load_init_weights(self) -> None:
        """Fine-tuning: the weights of ``init_weights`` only, with a fresh optimizer."""
        if not self.cfg.init_weights:
            return
        src = Path(self.cfg.init_weights)
        load_state_checked(self.model, load_checkpoint(src, map_location="cpu"), None, source=src)
        if self.ctx.is_main:
            log.info("initial weights from %s", src)

    def load_last(self) -> None:
        """Resume: model, optimizer, position, best score and this rank's RNG from last.pt."""
        if not self.last_path.is_file():
            raise CheckpointError(f"--resume: {self.last_path} not found (nothing to resume)")
        ckpt = load_checkpoint(self.last_path, map_location="cpu")
        changes = resume_config_changes(
            ckpt.get("train_config"), to_dict(self.cfg), to_dict(TrainConfig())
        )
        if changes and not self.force:
            raise ConfigError(
                f"--resume: the config differs from {self.last_path}'s in "
                f"{'; '.join(changes)} (only the step budget may change; --force continues "
                "with the new values)"
            )
        if changes and self.ctx.is_main:
            log.warning("--force: resuming with a changed config: %s", "; ".join(changes))
        load_state_checked(self.model, ckpt, self.cfg.model, source=self.last_path)
        if ckpt.get("optimizer"):
            self.optimizer.load_state_dict(ckpt["optimizer"])
            # the saved state carries the old hyper-parameters: a forced change takes effect
            opt = self.cfg.optim
            for group in self.optimizer.param_groups:
                group.update(lr=opt.lr, betas=tuple(opt.betas), weight_decay=opt.weight_decay)
        self._ema_state = (ckpt.get("extra") or {}).get("ema")
        self.step, self.epoch = int(ckpt["step"]), int(ckpt["epoch"])
        self.batch_in_epoch = int(ckpt.get("batch_in_epoch", 0))
        self.best_val = ckpt.get("best_val")
        old_cfg = ckpt.get("train_config")
        changed = changed_keys(old_cfg or {}, to_dict(self.cfg), (), to_dict(TrainConfig()))
        val_changes = [
            k
            for k, _, _ in changed
            if any(k == v or k.startswith(f"{v}.") for v in VALIDATION_KEYS)
        ]
        # an old score is no bar for scores of another validation: best.pt is scored again
        self._rescore_best = bool(val_changes) and old_cfg is not None
        # the position inside an epoch means nothing with another sharding of the batches
        same_layout = (
            ckpt.get("world_size") == self.world and ckpt.get("batch_size") == self.cfg.batch_size
        )
        if self.batch_in_epoch and not same_layout:
            log.warning(
                "resume with another world size / batch size: epoch %d restarts", self.epoch
            )
            self.batch_in_epoch = 0
        rngs = ckpt.get("rng") or []
        if self.rank < len(rngs) and rngs[self.rank] is not None:
            set_rng_state(rngs[self.rank])
            self._rng_restored = True
        if self.ctx.is_main:
            log.info("resumed from %s at step %d (epoch %d)", self.last_path, self.step, self.epoch)

    def start_ema(self) -> None:
        """With ``optim.ema_decay`` > 0: the average starts at last.pt's average or, without
        one (a new run, or EMA switched on at a resume), at the current weights."""
        if self.cfg.optim.ema_decay <= 0:
            return
        self.ema = copy.deepcopy(self.model).eval()
        for p in self.ema.parameters():
            p.requires_grad_(False)
        if self._ema_state is not None:
            load_state_checked(self.ema, {"model": self._ema_state}, None,
                               source=f"{self.last_path} (extra.ema)")  # fmt: skip
        elif self.resume and self.ctx.is_main:
            log.info("optim.ema_decay %g: the average starts at step %d's weights",
                     self.cfg.optim.ema_decay, self.step)  # fmt: skip
        self._ema_state = None

    @torch.no_grad()
    def update_ema(self) -> None:
        """``x_ema <- d x_ema + (1 - d) x`` for the parameters and the floating-point buffers
        (BatchNorm's running statistics: at batch 3 those of the last weights are an average
        over ~10 batches, noisier than the weights); other buffers are copied."""
        if self.ema is None:
            return
        d = self.cfg.optim.ema_decay
        trained = self.model.state_dict()
        for name, x in self.ema.state_dict().items():
            src = trained[name].detach()
            if x.is_floating_point():
                x.lerp_(src, 1.0 - d)
            else:
                x.copy_(src)

    def seed_rank(self) -> None:
        """Each rank its own RNG stream (augmentation, priors), unless last.pt restored it."""
        if not self._rng_restored:
            seed_everything(self.cfg.seed + 7919 * (self.rank + 1) + self.step)

    def open_run_folder(self) -> None:
        """Rank 0 prepares ``out_dir``: drops a resumed log's lines after the checkpoint or
        removes a forced-over run's files, and writes ``config.yaml``."""
        if self.ctx.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            if self.resume:
                truncate_log(self.log_path, self.step)
            elif self._old_run:  # --force: the new run replaces the old one, never mixes with it
                names = ", ".join(p.name for p in self._old_run)
                log.warning("--force: removing the earlier run's %s in %s", names, self.out)
                for path in self._old_run:
                    path.unlink(missing_ok=True)
            save_config(self.cfg, self.out)
        self.ctx.barrier()

    def wrap_model(self) -> None:
        """Forward and loss in one module; DistributedDataParallel around it when distributed."""
        self.net = LossModule(self.model, self.cfg.amp)
        if self.ctx.distributed:
            self.net = DistributedDataParallel(
                self.net,
                device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=self.cfg.find_unused_parameters,
            )

    # ------------------------------------------------------------------ the loop
    def train_epochs(self) -> None:
        """Epochs until ``epochs``, ``max_steps`` or ``max_time_s``, under a progress bar."""
        self.bar = self._progress_bar()
        self.net.train()
        try:
            while not self.done and self.epoch < self.cfg.epochs:
                self.train_epoch()
        finally:
            self.bar.close()

    def train_epoch(self) -> None:
        """The rest of the current epoch, then its end-of-epoch validation."""
        for batch in self.epoch_batches():
            self.train_step(batch)
            self.after_step()
            if self.done:
                return
        if self.cfg.val_every == 0:
            self.validate()
        self.epoch += 1
        self.batch_in_epoch = 0

    def epoch_batches(self) -> Iterable[Sample]:
        """This rank's batches of the current epoch after the ``batch_in_epoch`` done."""
        cfg, ds, skip = self.cfg, self.train_ds, self.batch_in_epoch
        if skip == 0:
            loader = make_loader(ds, cfg.batch_size, shuffle=True, num_workers=cfg.num_workers,
                                 seed=cfg.seed, distributed=True, num_replicas=self.world,
                                 rank=self.rank)  # fmt: skip
            set_epoch(loader, self.epoch)
            return loader
        # the order the sampler gives the whole epoch, without the batches already trained on
        sampler = DistributedSampler(ds, num_replicas=self.world, rank=self.rank, shuffle=True,
                                     seed=cfg.seed)  # fmt: skip
        sampler.set_epoch(self.epoch)
        rest = list(sampler)[skip * cfg.batch_size :]
        if hasattr(ds, "set_epoch"):
            ds.set_epoch(self.epoch)
        return make_loader(Subset(ds, rest), cfg.batch_size, shuffle=False,
                           num_workers=cfg.num_workers, seed=cfg.seed + self.epoch)  # fmt: skip

    def train_step(self, batch: Sample) -> None:
        """One optimizer step; a non-finite gradient norm skips the update (and is counted)."""
        self._step_t0 = time.perf_counter()
        losses = self.net(batch.to(self.device))
        grad_norm = self.backward(losses["total"])
        if torch.isfinite(grad_norm):  # equal on every rank (gradients are all-reduced)
            self.optimizer.step()
            self.update_ema()
        else:
            self.skipped += 1
            log.warning("step %d: non-finite gradient norm, update skipped", self.step)
        self.step += 1
        self.batch_in_epoch += 1
        self.bar.update(1)
        self.accumulate(losses, grad_norm)

    def backward(self, loss: torch.Tensor) -> torch.Tensor:
        """Gradients of ``loss``, clipped to ``optim.grad_clip``; returns their global norm."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.cfg.optim.grad_clip if self.cfg.optim.grad_clip > 0 else math.inf
        return torch.nn.utils.clip_grad_norm_(self.params, max_norm)

    def accumulate(self, losses: dict[str, Any], grad_norm: torch.Tensor) -> None:
        """Add the step's losses and gradient norm to the means of the next train log line."""
        for k, v in losses.items():
            f = _float(v)
            if f is not None:
                self._acc.setdefault(k, []).append(f)
        self._acc.setdefault("grad_norm", []).append(float(grad_norm))

    def after_step(self) -> None:
        """What is due after a step: log line, validation, last.pt, the stop conditions."""
        cfg, step = self.cfg, self.step
        if step % max(cfg.log_every, 1) == 0 or step == 1:
            self.log_train()
        if cfg.val_every > 0 and step % cfg.val_every == 0:
            self.validate()
        if cfg.checkpoint_every > 0 and step % cfg.checkpoint_every == 0:
            self.save(self.last_path)
        if self.reached_max_steps():
            self.stop("max_steps")
        elif cfg.max_time_s is not None and self.out_of_time():
            self.stop("max_time")

    # ------------------------------------------------------------------ stopping
    def reached_max_steps(self) -> bool:
        """Whether ``max_steps`` optimizer steps are done."""
        return self.cfg.max_steps is not None and self.step >= self.cfg.max_steps

    def out_of_time(self) -> bool:
        """Whether ``max_time_s`` has passed; rank 0's clock decides for every rank."""
        elapsed = time.perf_counter() - self.t_start
        flag = torch.tensor([elapsed > self.cfg.max_time_s], dtype=torch.int32)
        if self.ctx.distributed:
            dist.broadcast(flag, 0)
        return bool(flag.item())

    def stop(self, reason: str) -> None:
        """End the loop after this step, for ``reason`` (the summary's ``stopped``)."""
        self.stopped, self.done = reason, True

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Score the model on the validation frames, log it, and write best.pt on a new best."""
        self.last_val_step = self.step
        if self.val_ds is None:
            return
        model = self.ema or self.model
        with solver_iterations(model, self.cfg.val_solver_iterations):
            recs = validation_records(model, self.val_ds, self.cfg, self.ctx)
        metrics = metrics_of_records(recs)
        score = validation_score(recs, self.cfg.best_metric)
        improved = math.isfinite(score) and (self.best_val is None or score < self.best_val)
        if improved:
            self.best_val = score
        self.write_log({"kind": "val", "step": self.step, "epoch": self.epoch,
                        "metric": self.cfg.best_metric, "score": score, "best": self.best_val,
                        "improved": improved, "time": time.perf_counter() - self.t_start,
                        "protocol": self.validation_protocol(), "val": metrics,
                        "val_by_drive": drive_medians(recs)})  # fmt: skip
        if improved:
            self.save(self.best_path, best=True)

    def rescore_best(self) -> None:
        """After a resume that changed the validation (:data:`VALIDATION_KEYS`): ``best_val``
        becomes ``best.pt``'s score under the new validation (None without ``best.pt`` or a
        validation split), so that a later ``best.pt`` is better by the score it is chosen by.
        The RNG state is kept as it was, so that the training continues bit-exactly."""
        self.best_val = None
        if self.val_ds is None or not self.best_path.is_file():
            return
        ckpt = load_checkpoint(self.best_path, map_location="cpu")
        model = copy.deepcopy(self.model)
        load_state_checked(model, ckpt, self.cfg.model, source=self.best_path)
        state = rng_state()
        with solver_iterations(model, self.cfg.val_solver_iterations):
            recs = validation_records(model, self.val_ds, self.cfg, self.ctx)
        set_rng_state(state)
        score = validation_score(recs, self.cfg.best_metric)
        self.best_val = score if math.isfinite(score) else None
        weights = (ckpt.get("extra") or {}).get("weights", "last")  # best.pt's, not the run's
        self.write_log({"kind": "val_rescore", "step": self.step, "best_step": ckpt.get("step"),
                        "metric": self.cfg.best_metric, "score": score,
                        "protocol": {**self.validation_protocol(), "weights": weights},
                        "time": time.perf_counter() - self.t_start,
                        "val": metrics_of_records(recs),
                        "val_by_drive": drive_medians(recs)})  # fmt: skip
        if self.ctx.is_main:
            log.info("the validation changed: %s (step %s) scores %.4g under it",
                     self.best_path, ckpt.get("step"), score)  # fmt: skip

    def validation_protocol(self) -> dict[str, Any]:
        """What the validation score depends on (logged with each score)."""
        sample = to_dict(self.cfg.data.validation_sample())
        keep = ("image_size", "n_points", "sat_size_px", "crop_jitter_m")
        weights = "ema" if self.ema is not None else "last"
        return {"frames": self.cfg.val_max_frames, "weights": weights,
                "norm_stats": self.cfg.model.norm_stats,
                "solver_iterations": self.cfg.val_solver_iterations
                or self.cfg.model.solver.iterations,
                **{k: sample[k] for k in keep}}  # fmt: skip

    # ------------------------------------------------------------------ output
    def save(self, path: Path, best: bool = False) -> None:
        """Write a checkpoint of the run's state to ``path`` (every rank's RNG state in it).
        With an average of the weights, ``best`` writes it as the model (the weights that
        were validated), otherwise it rides along in ``extra["ema"]``."""
        states = self.ctx.gather(rng_state())  # every rank joins
        if self.ctx.is_main:
            model, extra = self.model, {}
            if self.ema is not None and best:
                model, extra = self.ema, {"weights": "ema"}
            elif self.ema is not None:
                extra = {"ema": {k: v.detach().cpu() for k, v in self.ema.state_dict().items()}}
            save_checkpoint(path, model, self.cfg.model, optimizer=self.optimizer,
                            epoch=self.epoch, step=self.step, batch_in_epoch=self.batch_in_epoch,
                            best_val=self.best_val, train_config=self.cfg, rng=states,
                            world_size=self.world, batch_size=self.cfg.batch_size,
                            extra=extra)  # fmt: skip
        self.ctx.barrier()

    def log_train(self) -> None:
        """A train line of the means since the last one, averaged over the ranks."""
        keys = sorted(self._acc)
        vals = torch.tensor([float(np.mean(self._acc[k])) for k in keys], dtype=torch.float64)
        if self.ctx.distributed:
            dist.all_reduce(vals)
            vals /= self.world
        entry: dict[str, Any] = {"kind": "train", "step": self.step, "epoch": self.epoch}
        for k, v in zip(keys, vals.tolist(), strict=True):
            entry["loss" if k == "total" else k] = v
        entry.update({"lr": self.optimizer.param_groups[0]["lr"], "skipped": self.skipped,
                      "step_s": time.perf_counter() - self._step_t0,
                      "time": time.perf_counter() - self.t_start})  # fmt: skip
        self.write_log(entry)
        self.bar.set_postfix(loss=f"{entry.get('loss', float('nan')):.4g}")
        self._acc = {}

    def write_log(self, entry: dict[str, Any]) -> None:
        """Append a line to ``log.jsonl`` (rank 0 only)."""
        if self.ctx.is_main:
            append_log(self.log_path, entry)

    def summary(self) -> dict[str, Any]:
        """``{"step", "epoch", "best_val", "best_metric", "stopped", "last", "best",
        "out_dir", "world_size", "time_s"}``."""
        return {
            "step": self.step,
            "epoch": self.epoch,
            "best_val": self.best_val,
            "best_metric": self.cfg.best_metric,
            "stopped": self.stopped,
            "last": str(self.last_path),
            "best": str(self.best_path) if self.best_path.is_file() else None,
            "out_dir": str(self.out),
            "world_size": self.world,
            "time_s": time.perf_counter() - self.t_start,
        }

    def _progress_bar(self) -> tqdm:
        per_epoch = math.ceil(math.ceil(len(self.train_ds) / self.world) / self.cfg.batch_size)
        total = per_epoch * self.cfg.epochs
        if self.cfg.max_steps is not None:
            total = min(total, int(self.cfg.max_steps))
        return tqdm(total=total, initial=min(self.step, total), desc="train", unit="step",
                    disable=None if (self.progress and self.ctx.is_main) else True)  # fmt: skip


__all__ = ["LossModule", "ModelFactory", "Trainer", "seed_everything"]
