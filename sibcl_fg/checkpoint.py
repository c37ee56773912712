"""Training checkpoints: plain data written atomically, read with ``weights_only=True`` only.

A checkpoint is one ``torch.save`` file holding a dict of plain data (tensors, numbers,
strings, lists, dicts, None), so that ``torch.load(path, weights_only=True)`` reads it and a
checkpoint can never run code when it is loaded::

    {"format": "sibcl_fg.checkpoint/1",
     "model": state_dict,                 # tensors, the model's own key names (no "module.")
     "model_config": {...},               # ModelConfig as a plain dict (to_dict)
     "optimizer": optimizer state dict or None,
     "epoch": int,                        # epoch being trained when saved
     "batch_in_epoch": int,               # batches of that epoch already done (resume)
     "step": int,                         # optimizer steps done
     "best_val": float or None,           # best validation score so far (lower is better)
     "train_config": {...} or None,       # the resolved TrainConfig as a plain dict
     "rng": {...} or None,                # RNG states (see rng_state), one per rank
     "world_size": int, "batch_size": int,
     "extra": {...}}                      # anything else plain (package version, time)

:func:`save_checkpoint` writes to a temporary file beside the target and renames it over the
target (a crash mid-write leaves the previous checkpoint intact). :func:`load_checkpoint` raises
:class:`CheckpointError` naming the file when it is missing, unreadable, not loadable with
``weights_only=True`` or not of this format. :func:`load_state_checked` loads a state dict into
a model and raises :class:`CheckpointError` listing the missing, unexpected and mismatched
keys (with shapes) and the model config keys that differ from the checkpoint's.

The commands find and load their model here: :func:`resolve_checkpoint` (a path as given, else
the bundled :data:`DEFAULT_CHECKPOINT`), :func:`model_config_of` (the checkpoint's model config
with overrides) and :func:`load_model` (the model with its weights, in eval mode on a device).
"""

from __future__ import annotations

import io
import logging
import os
import random
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from sibcl_fg.config import ConfigError, deep_merge, from_dict, to_dict
from sibcl_fg.errors import CheckpointError, OutputError
from sibcl_fg.io import atomic_write_bytes

FORMAT = "sibcl_fg.checkpoint/1"
"""The ``format`` tag of a checkpoint dict."""

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "assets" / "sibcl_default.pt"
"""The bundled default model, used when a command is given no checkpoint."""

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- RNG states
def rng_state() -> dict[str, Any]:
    """The RNG states of torch (CPU and CUDA), numpy's legacy global RNG and ``random``, as
    plain data (tensors, ints, lists) loadable with ``weights_only=True``."""
    np_state = np.random.get_state()  # noqa: NPY002 - the global RNG libraries draw from
    py_state = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(np_state[0]),
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": [int(py_state[0]), [int(v) for v in py_state[1]], py_state[2]],
        "cuda": None,
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    torch.set_rng_state(state["torch"].cpu().to(torch.uint8))
    n = state["numpy"]
    keys = n["keys"].cpu().numpy().astype(np.uint32)
    np.random.set_state(  # noqa: NPY002
        (n["name"], keys, int(n["pos"]), int(n["has_gauss"]), float(n["cached_gaussian"]))
    )
    py = state["python"]
    random.setstate((int(py[0]), tuple(int(v) for v in py[1]), py[2]))
    cuda = state.get("cuda")
    if cuda and torch.cuda.is_available():
        n_dev = torch.cuda.device_count()
        torch.cuda.set_rng_state_all([s.to(torch.uint8) for s in cuda[:n_dev]])


# --------------------------------------------------------------------------- save / load
def _plain(value: Any) -> Any:
    """Config objects -> plain dicts (paths as strings, tuples as lists)."""
    return None if value is None else to_dict(value)


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a DistributedDataParallel / DataParallel wrapper."""
    return getattr(model, "module", model)


def save_checkpoint(
    path: str | Path,
    model: torch.nn.Module | Mapping[str, torch.Tensor],
    model_config: Any,
    *,
    optimizer: torch.optim.Optimizer | Mapping[str, Any] | None = None,
    epoch: int = 0,
    step: int = 0,
    batch_in_epoch: int = 0,
    best_val: float | None = None,
    train_config: Any = None,
    rng: Any = None,
    world_size: int = 1,
    batch_size: int | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint dict (see the module docstring) atomically: temp file + rename, with
    the umask's file mode; temporary files of killed saves of ``path`` are removed first.

    A file that cannot be written (a full disk, no permission) raises :class:`OutputError`
    naming ``path``; an earlier file at ``path`` is then left as it was, and no temporary
    file stays."""
    from sibcl_fg import __version__

    path = Path(path)
    if isinstance(model, torch.nn.Module):
        state = _unwrap(model).state_dict()
    else:
        state = dict(model)
    opt_state = optimizer.state_dict() if hasattr(optimizer, "state_dict") else optimizer
    ckpt = {
        "format": FORMAT,
        "model": {k: v.detach().cpu() for k, v in state.items()},
        "model_config": _plain(model_config),
        "optimizer": opt_state,
        "epoch": int(epoch),
        "batch_in_epoch": int(batch_in_epoch),
        "step": int(step),
        "best_val": None if best_val is None else float(best_val),
        "train_config": _plain(train_config),
        "rng": rng,
        "world_size": int(world_size),
        "batch_size": None if batch_size is None else int(batch_size),
        "extra": {"package_version": __version__, **dict(extra or {})},
    }
    # serialised in memory first: torch's own file writer reports a full disk as a
    # RuntimeError naming nothing, a plain file write as an OSError naming the file
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    try:
        return atomic_write_bytes(path, buf.getbuffer(), clean_stale=True)
    except OSError as err:
        why = os.strerror(err.errno) if err.errno else str(err)  # the path is named once
        raise OutputError(f"{path}: cannot write the checkpoint: {why}") from err


def _load_failure(path: Path, err: Exception) -> str:
    """Why ``torch.load`` could not read ``path``, in one line and without torch's advice on
    loading it some unsafe way."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()
    if "Weights only load failed" in text:
        found = re.search(r"WeightsUnpickler error:\s*(.+?)(?:\.\s+Please use|\n|$)", text)
        what = found.group(1).strip() if found else "objects other than tensors and plain data"
        return f"it holds objects that loading would have to run code for: {what[:200]}"
    try:
        if path.stat().st_size == 0:
            return "the file is empty"
    except OSError:
        pass
    first = text.splitlines()[0].split(". ")[0] if text else ""
    detail = f"{type(err).__name__}: {first[:200]}" if first else type(err).__name__
    return f"not a readable torch file: {detail}"


def load_checkpoint(path: str | Path, map_location: Any = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``torch.load(..., weights_only=True)`` (never runs code).

    Raises :class:`CheckpointError` naming the file when it is missing, cannot be unpickled
    with ``weights_only=True`` (not a torch file, or one holding code / arbitrary objects), or
    is not a dict with ``format == "sibcl_fg.checkpoint/1"``, a ``model`` state dict and a
    ``model_config`` mapping.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # every failure means "not a checkpoint"
        raise CheckpointError(
            f"{path}: not a sibcl_fg checkpoint ({_load_failure(path, err)})"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(
            f"{path}: not a sibcl_fg checkpoint (expected a dict with format {FORMAT!r}, "
            f"got {got!r})"
        )
    if not isinstance(ckpt.get("model"), Mapping) or not all(
        isinstance(v, torch.Tensor) for v in ckpt["model"].values()
    ):
        raise CheckpointError(f"{path}: checkpoint has no model state dict of tensors")
    if not isinstance(ckpt.get("model_config"), Mapping):
        raise CheckpointError(f"{path}: checkpoint has no model_config mapping")
    return ckpt


def config_differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two plain config dicts: ``"key: a != b"``."""
    a, b = _plain(a), _plain(b)
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for key in sorted(set(a) | set(b), key=str):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in a:
                out.append(f"{name}: missing in the checkpoint, {b[key]!r} requested")
            elif key not in b:
                out.append(f"{name}: {a[key]!r} in the checkpoint, unknown to the config")
            else:
                out.extend(config_differences(a[key], b[key], name))
        return out
    if a != b:
        return [f"{prefix or '<root>'}: {a!r} in the checkpoint != {b!r} requested"]
    return []


def state_dict_mismatches(
    model: torch.nn.Module, state: Mapping[str, torch.Tensor]
) -> dict[str, list[str]]:
    """``{"missing": [...], "unexpected": [...], "shape": ["key: ckpt (..) != model (..)"]}``."""
    own = _unwrap(model).state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shape = [
        f"{k}: {tuple(state[k].shape)} in the checkpoint != {tuple(own[k].shape)} in the model"
        for k in sorted(set(own) & set(state))
        if tuple(own[k].shape) != tuple(state[k].shape)
    ]
    return {"missing": missing, "unexpected": unexpected, "shape": shape}


def _listing(title: str, items: list[str], limit: int = 20) -> str:
    more = f"\n    ... and {len(items) - limit} more" if len(items) > limit else ""
    return f"\n  {title} ({len(items)}):\n    " + "\n    ".join(items[:limit]) + more


def load_state_checked(
    model: torch.nn.Module,
    ckpt: Mapping[str, Any],
    requested_config: Any = None,
    source: str | Path = "checkpoint",
) -> list[str]:
    """Load ``ckpt["model"]`` into ``model`` strictly.

    Raises :class:`CheckpointError` naming ``source`` and listing the missing and unexpected
    keys, the shape mismatches and the model config keys that differ between the checkpoint
    and ``requested_config`` when the state dict does not fit. Returns the config differences
    (an empty list when the configs agree); differences that leave the state dict fitting (e.g.
    solver iterations) are allowed.
    """
    diffs = []
    if requested_config is not None:
        diffs = config_differences(ckpt.get("model_config", {}), requested_config)
    # parameters added after a checkpoint was written start at the model's defaults
    state = dict(ckpt["model"])
    own = _unwrap(model).state_dict()
    for key in getattr(_unwrap(model), "optional_state_keys", ()):
        if key not in state and key in own:
            state[key] = own[key]
    ckpt = {**ckpt, "model": state}
    bad = state_dict_mismatches(model, ckpt["model"])
    if any(bad.values()):
        msg = f"{source}: the checkpoint's model does not fit the requested model config"
        if diffs:
            msg += _listing("model config keys that differ", diffs)
        if bad["shape"]:
            msg += _listing("tensors of another shape", bad["shape"])
        if bad["missing"]:
            msg += _listing("keys the model needs but the checkpoint lacks", bad["missing"])
        if bad["unexpected"]:
            msg += _listing("keys in the checkpoint the model does not have", bad["unexpected"])
        raise CheckpointError(msg)
    _unwrap(model).load_state_dict(ckpt["model"], strict=True)
    return diffs


# --------------------------------------------------------------------------- models
def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """``checkpoint`` as given, else the bundled :data:`DEFAULT_CHECKPOINT`, else a
    ``FileNotFoundError`` saying how to train one."""
    if checkpoint is not None and str(checkpoint) != "":
        return Path(checkpoint)
    if DEFAULT_CHECKPOINT.is_file():
        return DEFAULT_CHECKPOINT
    raise FileNotFoundError(
        f"no --checkpoint given and the bundled default model {DEFAULT_CHECKPOINT} does not "
        "exist; train one with `sibcl-fg train --config configs/sibcl_light.yaml --out DIR` "
        "and pass --checkpoint DIR/best.pt"
    )


def model_config_of(ckpt: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> Any:
    """The ``ModelConfig`` of a checkpoint with ``overrides`` (nested keys) merged in;
    :class:`CheckpointError` when the two do not make a valid config."""
    from sibcl_fg.models import ModelConfig

    merged = deep_merge(dict(ckpt["model_config"]), dict(overrides or {}))
    try:
        return from_dict(ModelConfig, merged, prefix="model")
    except (ConfigError, TypeError) as err:
        raise CheckpointError(f"model config of the checkpoint + overrides: {err}") from err


def load_model(
    ckpt: Mapping[str, Any],
    overrides: Mapping[str, Any] | None = None,
    *,
    device: torch.device | str = "cpu",
    factory: Callable[[Any], torch.nn.Module] | None = None,
    source: str | Path = "checkpoint",
    log_differences: bool = True,
) -> tuple[torch.nn.Module, Any]:
    """``(model, model config)``: the model built by ``factory`` (default ``SIBCLModel``) from
    :func:`model_config_of` ``(ckpt, overrides)``, the checkpoint's weights loaded strictly
    (:func:`load_state_checked`), in eval mode on ``device``. Config differences that leave
    the weights fitting are logged (``log_differences``)."""
    if factory is None:
        from sibcl_fg.models import SIBCLModel

        factory = SIBCLModel
    model_cfg = model_config_of(ckpt, overrides)
    model = factory(model_cfg)
    diffs = load_state_checked(model, ckpt, model_cfg, source=source)
    if diffs and log_differences:
        log.info("model config differs from the checkpoint's: %s", "; ".join(diffs))
    model.to(device).eval()
    return model, model_cfg


def model_from_checkpoint(
    path: str | Path,
    model_config: Any = None,
    map_location: Any = "cpu",
    factory: Any = None,
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """``(model, checkpoint)``: the model built from ``model_config`` (a ``ModelConfig``; by
    default the checkpoint's own ``model_config``) by ``factory`` (default
    ``sibcl_fg.models.SIBCLModel``) with the checkpoint's weights loaded strictly.

    Raises :class:`CheckpointError` for a file that is not a checkpoint, a ``model_config``
    stored in it that the current ``ModelConfig`` does not accept, or weights that do not fit.
    """
    ckpt = load_checkpoint(path, map_location=map_location)
    if factory is None or model_config is None:
        from sibcl_fg.models import ModelConfig, SIBCLModel

        factory = factory or SIBCLModel
        if model_config is None:
            try:
                model_config = from_dict(ModelConfig, ckpt["model_config"], prefix="model")
            except (ConfigError, TypeError) as err:
                raise CheckpointError(
                    f"{path}: the checkpoint's model_config does not fit this version's "
                    f"ModelConfig: {err}"
                ) from err
    model = factory(model_config)
    load_state_checked(model, ckpt, model_config, source=path)
    return model, ckpt


__all__ = [
    "DEFAULT_CHECKPOINT",
    "FORMAT",
    "CheckpointError",
    "config_differences",
    "load_checkpoint",
    "load_model",
    "load_state_checked",
    "model_config_of",
    "model_from_checkpoint",
    "resolve_checkpoint",
    "rng_state",
    "save_checkpoint",
    "set_rng_state",
    "state_dict_mismatches",
]
