"""Shared fixtures of the dataset tests: one small synthetic world, generated once a session.

``synth_root``: a world written by :func:`sibcl_fg.synth.export.synthesize` (the
``sibcl-fg synth`` pipeline) with :data:`SYNTH_ARGS`: a small suburb (train drive 1, test1
drive 2) and a rural test town (test2), 5 frames a drive, in the KITTI raw / KITTI-CVL / XYZ
tile layouts (``world.json`` describes it). Treat it as read-only: it is shared by all dataset
tests of the session. Generating it takes ~45 s on 2 cores; set ``SIBCL_FG_TEST_WORLD`` to a
folder to keep the world between sessions (it is regenerated there when its ``world.json``
was made with other arguments).

``sibcl_grid_root``: the same world's satellite as SIBCL grid tiles (``satmap_18/``,
``raw_data/kitti_split/``, ``raw_data/<date>`` symlinked to the world's drives), written by
:func:`sibcl_fg.synth.sibcl_layout.write_sibcl_grid`.

``run_script``: runs ``scripts/<name>`` with this Python (the script tests).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SYNTH_ARGS = {
    "style": "suburb",
    "seed": 5,
    "n_drives": 2,
    "frames": 5,
    "size_m": 160.0,
    "margin_m": 140.0,
    "test_style": "rural",
}
"""Arguments of ``synthesize`` for the shared world (= ``sibcl-fg synth --town suburb --seed 5
--drives 2 --frames 5 --size 160 --margin 140 --test-town rural``)."""


def _matches(root: Path) -> bool:
    path = root / "world.json"
    if not path.is_file():
        return False
    try:
        cmd = json.loads(path.read_text())["config"]["command"]
    except (ValueError, KeyError, TypeError):
        return False
    want = {
        "style": SYNTH_ARGS["style"],
        "seed": SYNTH_ARGS["seed"],
        "drives": SYNTH_ARGS["n_drives"],
        "frames": SYNTH_ARGS["frames"],
        "size_m": SYNTH_ARGS["size_m"],
        "test_style": SYNTH_ARGS["test_style"],
        "margin_m": SYNTH_ARGS["margin_m"],
    }
    return all(cmd.get(k) == v for k, v in want.items())


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Root of the shared small synthetic world (read-only)."""
    from sibcl_fg.synth.export import synthesize

    cached = os.environ.get("SIBCL_FG_TEST_WORLD")
    root = Path(cached) if cached else tmp_path_factory.mktemp("synth_world")
    if not _matches(root):
        synthesize(root, **SYNTH_ARGS)  # type: ignore[arg-type]
    return root


@pytest.fixture(scope="session")
def sibcl_grid_root(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shared world in SIBCL's layout: ``satmap_18/`` grid tiles, ``raw_data/kitti_split``
    and ``raw_data/<date>`` linked to the world's drives (read-only)."""
    from sibcl_fg.synth.sibcl_layout import write_sibcl_grid

    out = tmp_path_factory.mktemp("sibcl_grid")
    write_sibcl_grid(synth_root, out, link_raw_from=synth_root)
    return out


@pytest.fixture(scope="session")
def synth_world(synth_root: Path) -> dict:
    """The shared world's ``world.json``."""
    return json.loads((synth_root / "world.json").read_text())


@pytest.fixture(scope="session")
def synth_town(synth_world: dict):
    """``(town, frame)``: the main town regenerated from ``world.json`` (the generator is
    deterministic; ~0.3 s) and its local ENU frame (``LocalFrame`` at the town origin)."""
    from sibcl_fg.geometry.geodesy import LocalFrame
    from sibcl_fg.synth.town import generate_town
    from sibcl_fg.synth.world import TownConfig

    main = next(t for t in synth_world["towns"] if t["role"] == "main")
    town = generate_town(TownConfig(**main["config"]))
    lf = main["local_frame"]
    return town, LocalFrame(lf["lat0_deg"], lf["lon0_deg"], lf["alt0_m"])


@pytest.fixture(scope="session")
def run_script() -> Callable[..., subprocess.CompletedProcess]:
    """``run_script("name.py", *args)``: ``scripts/name.py`` run with this Python, the args as
    strings, stdout and stderr captured as text."""

    def run(name: str, *args: object) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(REPO / "scripts" / name), *map(str, args)],
                              capture_output=True, text=True)  # fmt: skip

    return run
