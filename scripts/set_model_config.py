"""Write a copy of a checkpoint whose model config has some keys set (weights untouched),
e.g. the test-time normalisation of the bundled model:

    python scripts/set_model_config.py IN.pt OUT.pt norm_stats=batch [--in-place]

The new config is checked as ``sibcl-fg evaluate`` would (unknown keys and bad values are
refused); OUT.pt is written atomically and may be IN.pt only with ``--in-place``.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import torch

from sibcl_fg.checkpoint import load_checkpoint, model_config_of
from sibcl_fg.config import ConfigError, parse_overrides, to_dict
from sibcl_fg.errors import CheckpointError, OutputError
from sibcl_fg.io import atomic_write_bytes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("overrides", nargs="+", help="model config key=value")
    ap.add_argument("--in-place", action="store_true", help="allow OUT.pt to be IN.pt")
    args = ap.parse_args()
    try:
        if args.dst.resolve() == args.src.resolve() and not args.in_place:
            raise OutputError(f"{args.dst}: is the input checkpoint (pass --in-place)")
        ckpt = load_checkpoint(args.src)
        overrides = parse_overrides(args.overrides)
        # validated as evaluate would: unknown keys and bad values raise
        config = to_dict(model_config_of(ckpt, overrides))
        ckpt["model_config"] = {**ckpt.get("model_config", {}),
                                **{k: config[k] for k in overrides}}  # fmt: skip
        buf = io.BytesIO()
        torch.save(ckpt, buf)
        atomic_write_bytes(args.dst, buf.getbuffer())
    except (ConfigError, CheckpointError, OutputError) as err:
        sys.exit(f"set_model_config: {err}")
    print(f"{args.dst}: model config {', '.join(args.overrides)}")


if __name__ == "__main__":
    main()
