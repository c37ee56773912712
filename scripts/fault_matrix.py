"""Fault-injection matrix of the ``sibcl-fg`` command line: bad inputs, kills and full disks.

Every case runs one ``sibcl-fg`` command as a subprocess (the console script of this
environment) on a tiny world and a tiny trained checkpoint that the script makes itself in a
temporary folder (``sibcl-fg synth`` / ``sibcl-fg train``, as the reliability tests make their
tiny worlds; shared by all cases, cloned with hard links where a case breaks a file: a file is
replaced, never written in place). Case kinds: missing / empty / truncated / binary / garbage
files (images, scans, OXTS, calibration, timestamps, split lists, satellite tiles,
``world.json``, checkpoints, YAML configs, run folders, trajectories), unknown config keys,
out-of-range numbers (negative, zero, NaN, inf, huge) and wrong types, output paths that are
files / read-only folders / hold another run, a user file inside an output folder, SIGKILL
mid-run then a rerun, and a full disk (a 2 MB tmpfs; mounting needs root, the cases are
skipped otherwise).

Each case says what it expects (``clear_error`` or ``ok``) and what a wrong exit 0 would be
for it; the outcome is classified from the exit status, stderr and the file system:

* ``clear_error``: nonzero exit, a one- or two-line message naming the file, key or option,
  no traceback;
* ``ok``: exit 0 and the outputs the case checks are sensible (valid input, or recovered as
  documented: a resumed training, a skipped frame);
* ``crash``: a traceback, a message naming nothing, a hang or a memory blow-up;
* ``silent``: exit 0 where the input was bad, or outputs that are nonsense;
* ``partial``: outputs that look complete but are not (after a kill or a full disk);
* ``data_loss``: a file or folder that existed before the command (the user's) changed or
  went away.

A second tier, the key sweep, tries the values -1, 0, nan, inf and 1e12 on every numeric
config key of ``train``, ``evaluate``, ``smooth`` and ``demo`` and every numeric option (the
keys are listed from the config dataclasses). It only asks whether a value is refused before
the command does any work, so each command reads an empty dataset root: a value that passes
the checks fails on the first file it looks for there (verdict ``accepted``). The sweep forks
its commands from a process that imported the package once (~0.2 s a value); which values a
key takes is the tables :data:`SWEEP_NEGATIVE_OK`, :data:`SWEEP_ZERO_OK` and
:data:`SWEEP_HUGE_BAD` (NaN and inf: none).

Usage (niced: the commands share the machine)::

    nice .venv/bin/python scripts/fault_matrix.py --out results.json   # everything
    nice .venv/bin/python scripts/fault_matrix.py --list               # the cases
    nice .venv/bin/python scripts/fault_matrix.py --only 'evaluate/*' --workdir /tmp/fm

``--workdir`` keeps the shared world, checkpoint and runs between invocations (~3 minutes to
make; remade when their arguments change). On a loaded 2-core machine the cases take ~15
minutes (3 at a time), the key sweep ~2. The JSON holds every case (command, kind,
expectation, verdict, exit status, the message, the reason), the sweep's records, and the
counts per verdict and per command.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import errno
import fnmatch
import hashlib
import io
import json
import logging
import math
import os
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import types
import zipfile
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent / "sibcl-fg"
VERDICTS = ("clear_error", "ok", "crash", "silent", "partial", "data_loss")
COMMANDS = ("synth", "train", "evaluate", "smooth", "demo", "plot", "drift", "calibrate")
IS_ROOT = os.geteuid() == 0
MEMORY_LIMIT_MB = 6000
"""A case whose command grows beyond this resident size is killed and counted a crash."""

WORLD_ARGS = [
    "--town",
    "rural",
    "--seed",
    "3",
    "--drives",
    "2",
    "--frames",
    "10",
    "--size",
    "60",
    "--margin",
    "20",
]
"""The shared world: drive 1 = train (9 frames) + val (1), drive 2 = test1 (10 frames)."""
TINY_SYNTH = [
    "--town",
    "rural",
    "--seed",
    "3",
    "--drives",
    "1",
    "--frames",
    "2",
    "--size",
    "60",
    "--margin",
    "20",
]
"""``synth`` options of the smallest world (the synth cases)."""

TRAIN_CFG: dict[str, Any] = {
    "model": {"encoder": "light", "channels": [16, 16, 8], "solver": {"iterations": 2}},
    "data": {
        "train_split": "train",
        "val_split": "val",
        "layout": "tiles",
        "sample": {"image_size": [96, 32], "n_points": 64, "sat_size_px": 128},
    },
    "batch_size": 2,
    "max_steps": 2,
    "log_every": 1,
    "val_every": 2,
    "val_max_frames": 1,
    "checkpoint_every": 1,
    "num_workers": 0,
    "device": "cpu",
}
"""The tiny training of the shared checkpoint (``data.root`` is added)."""
SMOOTH = [
    "progress=false",
    "device=cpu",
    "calibration=",
    "sample.image_size=[96,32]",
    "sample.n_points=64",
    "sample.sat_size_px=128",
    "sat_window_px=256",
    "sat_window_step_px=128",
]
"""Overrides of every ``smooth`` case: the checkpoint's tiny sizes."""
DEMO = [
    "progress=false",
    "device=cpu",
    "frame_figures=1",
    "smooth.calibration=",
    "smooth.sample.image_size=[96,32]",
    "smooth.sample.n_points=64",
    "smooth.sample.sat_size_px=128",
    "smooth.sat_window_px=256",
    "smooth.sat_window_step_px=128",
]
"""Overrides of every ``demo`` case."""
EVAL = ["device=cpu", "max_frames=2"]
"""Overrides of every ``evaluate`` case."""

_LOG_LINE = re.compile(r"^\d\d:\d\d:\d\d (DEBUG|INFO|WARNING|ERROR|CRITICAL) ")
_MOUNTS: list[Path] = []
_MOUNTS_LOCK = threading.Lock()
_RUNNING: set[int] = set()
"""Process groups of the commands running now (killed when the matrix is stopped)."""


# --------------------------------------------------------------------------- running
@dataclass
class Outcome:
    """What one command did."""

    rc: int | None
    stdout: str
    stderr: str
    seconds: float
    timed_out: bool = False
    memory_mb: float = 0.0
    memory_killed: bool = False


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0.0


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        {
            "COLUMNS": "400",
            "TERM": "dumb",
            "NO_COLOR": "1",
            "PYTHONUNBUFFERED": "1",
            "OMP_NUM_THREADS": "1",
            "MKL_NUM_THREADS": "1",
        }
    )
    env.pop("SIBCL_FG_TEST_WORLD", None)
    return env


def run_command(
    args: list[str],
    cwd: Path,
    timeout: float = 300.0,
    kill_when: Callable[[float], bool] | None = None,
) -> tuple[Outcome, bool]:
    """Run ``sibcl-fg *args`` (niced); with ``kill_when(elapsed_s)``, SIGKILL the process group
    as soon as it returns True. Returns the outcome and whether the kill happened."""
    cmd = [str(BIN), *args]
    t0 = time.monotonic()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            cmd, cwd=cwd, stdout=out, stderr=err, env=_env(), start_new_session=True
        )
        _RUNNING.add(proc.pid)
        killed = timed_out = mem_killed = False
        peak = 0.0
        while proc.poll() is None:
            elapsed = time.monotonic() - t0
            peak = max(peak, _rss_mb(proc.pid))
            if peak > MEMORY_LIMIT_MB:
                mem_killed = True
            elif elapsed > timeout:
                timed_out = True
            elif kill_when is not None and kill_when(elapsed):
                killed = True
            if killed or timed_out or mem_killed:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                break
            time.sleep(0.2)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # children left behind
        _RUNNING.discard(proc.pid)
        out.seek(0)
        err.seek(0)
        res = Outcome(
            proc.returncode,
            out.read().decode("utf-8", "replace"),
            err.read().decode("utf-8", "replace"),
            time.monotonic() - t0,
            timed_out,
            peak,
            mem_killed,
        )
    return res, killed


def error_lines(res: Outcome) -> list[str]:
    """The error message of a failed command: the ``sibcl-fg: error:`` line(s) of stderr, the
    content of typer's usage-error box, or the last lines of stderr (stdout when it is empty)."""
    for text in (res.stderr, res.stdout):
        lines = [ln.rstrip() for ln in text.splitlines()]
        for i, ln in enumerate(lines):
            if ln.startswith("sibcl-fg: error:"):
                rest = [x for x in lines[i:] if x.strip() and not _LOG_LINE.match(x)]
                return [x for x in rest if not x.startswith("Usage:")]
        for i, ln in enumerate(lines):
            if ln.lstrip().startswith("╭─ Error"):
                body = []
                for x in lines[i + 1 :]:
                    if x.lstrip().startswith("╰"):
                        break
                    body.append(x.strip().strip("│").strip())
                return [" ".join(" ".join(body).split())]
        for ln in lines:
            if ln.startswith("Error:"):
                return [ln]
    lines = [ln.rstrip() for ln in (res.stderr or res.stdout).splitlines()]
    tail = [x for x in lines if x.strip() and not _LOG_LINE.match(x) and "\r" not in x]
    return tail[-3:]


# --------------------------------------------------------------------------- snapshots
def snapshot(paths: list[Path]) -> dict[str, str]:
    """``{path: sha256 or "<dir>"}`` of every file and folder under ``paths``."""
    out: dict[str, str] = {}
    for p in paths:
        if p.is_symlink():
            out[str(p)] = "-> " + os.readlink(p)
        elif p.is_dir():
            out[str(p)] = "<dir>"
            for q in sorted(p.rglob("*")):
                if q.is_symlink():
                    out[str(q)] = "-> " + os.readlink(q)
                elif q.is_dir():
                    out[str(q)] = "<dir>"
                elif q.is_file():
                    out[str(q)] = hashlib.sha256(q.read_bytes()).hexdigest()
        elif p.is_file():
            out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def changed(before: dict[str, str], after: dict[str, str]) -> list[str]:
    """Entries of ``before`` that are gone or differ in ``after``."""
    return [k for k, v in before.items() if after.get(k) != v]


# --------------------------------------------------------------------------- fixtures
@dataclass
class Fixtures:
    """The shared inputs of every case (read-only)."""

    root: Path
    world: Path
    date: str
    drive_train: str
    drive_test: str
    train_cfg: Path
    ckpt: Path
    smooth_run: Path
    eval_run: Path
    demo_run: Path
    smooth_help: str = ""  # `sibcl-fg smooth --help`
    smooth_keys: str = ""  # the smooth config's keys (SmoothConfig fields)

    def drive_dir(self, world: Path | None = None, drive: str | None = None) -> Path:
        return (world or self.world) / "raw_data" / self.date / (drive or self.drive_test)


def _check(res: Outcome, what: str) -> None:
    if res.rc != 0:
        raise SystemExit(f"fixture {what} failed (exit {res.rc}):\n{res.stderr[-3000:]}")


def build_fixtures(root: Path, say: Callable[[str], None]) -> Fixtures:
    """Make (or reuse) the world, the checkpoint and the runs the cases read."""
    root.mkdir(parents=True, exist_ok=True)
    stamp = root / "fixtures.json"
    want = {"world": WORLD_ARGS, "train": TRAIN_CFG, "smooth": SMOOTH, "demo": DEMO, "eval": EVAL}
    old = json.loads(stamp.read_text()) if stamp.is_file() else None
    if old is not None and old.get("args") != want:
        say("fixture arguments changed: rebuilding")
        for name in ("world", "run", "smooth_single", "eval_run", "demo"):
            shutil.rmtree(root / name, ignore_errors=True)
        stamp.unlink()
        old = None
    world = root / "world"
    if old is None:
        shutil.rmtree(world, ignore_errors=True)
        t0 = time.monotonic()
        res, _ = run_command(["synth", *WORLD_ARGS, "--out", str(world)], root, timeout=900)
        _check(res, "synth")
        say(f"world: {time.monotonic() - t0:.0f} s")
    raw = world / "raw_data"
    date = sorted(p.name for p in raw.iterdir() if p.is_dir())[0]
    drives = sorted(p.name for p in (raw / date).iterdir() if p.is_dir())
    cfg = root / "train.yaml"
    cfg.write_text(yaml.safe_dump(_train_dict(world)))
    fx = Fixtures(
        root,
        world,
        date,
        drives[0],
        drives[-1],
        cfg,
        root / "run" / "last.pt",
        root / "smooth_single",
        root / "eval_run",
        root / "demo",
    )
    if old is None:
        t0 = time.monotonic()
        res, _ = run_command(
            ["train", "--config", str(cfg), "--out", str(root / "run")], root, timeout=900
        )
        _check(res, "train")
        say(f"checkpoint: {time.monotonic() - t0:.0f} s")
        jobs = {
            "smooth": [
                "smooth",
                "--data",
                str(world),
                "--drive",
                fx.drive_test,
                "--checkpoint",
                str(fx.ckpt),
                "--mode",
                "single",
                "--out",
                str(fx.smooth_run),
                *SMOOTH,
            ],
            "evaluate": [
                "evaluate",
                "--data",
                str(world),
                "--split",
                str(world / "test1_files.txt"),
                "--checkpoint",
                str(fx.ckpt),
                "--out",
                str(fx.eval_run),
                *EVAL,
            ],
            "demo": [
                "demo",
                "--data",
                str(world),
                "--drive",
                fx.drive_test,
                "--checkpoint",
                str(fx.ckpt),
                "--frames",
                "3",
                "--out",
                str(fx.demo_run),
                *DEMO,
            ],
        }
        t0 = time.monotonic()
        with ThreadPoolExecutor(3) as pool:
            futs = {k: pool.submit(run_command, a, root, 900) for k, a in jobs.items()}
            for k, fut in futs.items():
                _check(fut.result()[0], k)
        say(f"smooth, evaluate and demo runs: {time.monotonic() - t0:.0f} s")
        stamp.write_text(json.dumps({"args": want}))
    runs = sorted(p for p in fx.demo_run.iterdir() if p.is_dir() and not p.is_symlink())
    fx.demo_run = runs[-1]
    res, _ = run_command(["smooth", "--help"], root, 60)
    fx.smooth_help = res.stdout
    res, _ = run_command(["smooth", "--data", str(root), "--drive", "d", "no_such_key=1"], root)
    fx.smooth_keys = res.stderr
    return fx


def _train_dict(world: Path, **top: Any) -> dict[str, Any]:
    d = json.loads(json.dumps(TRAIN_CFG))
    d["data"]["root"] = str(world)
    for key, value in top.items():
        node = d
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return d


# --------------------------------------------------------------------------- case envs
class Env:
    """A case's own folder and helpers to break copies of the shared inputs."""

    def __init__(self, fx: Fixtures, folder: Path) -> None:
        self.fx = fx
        self.dir = folder
        self.cleanups: list[Callable[[], None]] = []

    def path(self, name: str) -> Path:
        return self.dir / name

    def clone(self, src: Path, name: str) -> Path:
        """A copy of folder ``src`` made of hard links (break files with :meth:`replace`)."""
        dst = self.dir / name
        shutil.copytree(src, dst, copy_function=os.link, symlinks=True)
        return dst

    def world(self) -> Path:
        return self.clone(self.fx.world, "world")

    def copy(self, src: Path, name: str) -> Path:
        """A real copy of folder ``src`` (for commands that write into it)."""
        dst = self.dir / name
        shutil.copytree(src, dst, symlinks=True)
        return dst

    @staticmethod
    def replace(path: Path, data: bytes | str) -> Path:
        """Replace ``path`` by a new file (never writing through a hard link)."""
        path.unlink(missing_ok=True)
        path.write_bytes(data.encode() if isinstance(data, str) else data)
        return path

    def file(self, name: str, data: bytes | str) -> Path:
        path = self.dir / name
        path.parent.mkdir(parents=True, exist_ok=True)
        return self.replace(path, data)

    def train_cfg(
        self, world: Path | None = None, name: str = "train.yaml", **changes: Any
    ) -> Path:
        """A copy of the tiny training config; ``changes`` use ``__`` for the dots of dotted
        keys (``data__val_split=""``)."""
        d = _train_dict(
            world or self.fx.world, **{k.replace("__", "."): v for k, v in changes.items()}
        )
        return self.file(name, yaml.safe_dump(d))

    def user_file(self, folder: Path, name: str = "notes.txt") -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        return self.replace(folder / name, "the user's notes, not the program's\n")

    def mount(self, name: str, size: str = "2m", readonly: bool = False) -> Path:
        """A tmpfs of ``size`` (read-only: an unwritable folder even for root)."""
        path = self.dir / name
        path.mkdir(parents=True, exist_ok=True)
        opts = f"size={size}" + (",ro" if readonly else "")
        subprocess.run(
            ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)],
            check=True,
            capture_output=True,
        )
        with _MOUNTS_LOCK:
            _MOUNTS.append(path)
        self.cleanups.append(lambda: _umount(path))
        return path

    def readonly(self, name: str = "ro") -> Path:
        """A folder nobody can write (a read-only tmpfs as root, mode 0555 otherwise)."""
        if IS_ROOT:
            return self.mount(name, "1m", readonly=True)
        path = self.dir / name
        path.mkdir()
        path.chmod(0o555)
        self.cleanups.append(lambda: path.chmod(0o755))
        return path

    def full_disk(self, name: str = "disk", free: int = 0) -> Path:
        """A 2 MB tmpfs filled up to ``free`` bytes (rounded to pages)."""
        path = self.mount(name, "2m")
        filler = path / ".filler"
        chunk = b"\0" * 4096
        with open(filler, "wb", buffering=0) as f:
            try:
                while True:
                    f.write(chunk)
                    f.flush()
            except OSError as err:
                if err.errno != errno.ENOSPC:
                    raise
        if free:
            size = filler.stat().st_size
            with open(filler, "r+b") as f:
                f.truncate(max(size - free, 0))
        return path


def _umount(path: Path) -> None:
    subprocess.run(["umount", "-l", str(path)], capture_output=True)
    with _MOUNTS_LOCK:
        if path in _MOUNTS:
            _MOUNTS.remove(path)


# --------------------------------------------------------------------------- cases
Check = Callable[[Outcome], str | None]


@dataclass
class Kill:
    """SIGKILL the first run once ``when(elapsed_s)``; ``state()`` names what looks complete but
    is not (else None); then ``rerun`` is run and judged as the case (expected to recover)."""

    when: Callable[[float], bool]
    state: Callable[[], str | None]
    rerun: list[str]


@dataclass
class Spec:
    """How to run and judge one case."""

    args: list[str]
    mentions: tuple[str, ...] = ()  # a clear error names one of these
    guards: tuple[Path, ...] = ()  # the user's files: must be unchanged afterwards
    check: Check | None = None  # on exit 0: None when the outputs are sensible, else why not
    after: Callable[[], str | None] | None = (
        None  # any exit: outputs that look complete but are not
    )
    kill: Kill | None = None
    timeout: float = 300.0
    skip: str | None = None


@dataclass
class Case:
    """One row of the matrix."""

    name: str
    command: str
    kind: str
    what: str
    expect: str  # clear_error | ok
    silent: str  # what an exit 0 would mean for this case
    build: Callable[[Env], Spec]
    cost: float = 1.0  # rough relative run time (the longest start first)


CASES: list[Case] = []


def case(
    command: str,
    name: str,
    kind: str,
    what: str,
    silent: str = "",
    expect: str = "clear_error",
    cost: float = 1.0,
) -> Callable[[Callable[[Env], Spec]], Callable[[Env], Spec]]:
    """Register a case built by the decorated function."""

    def deco(fn: Callable[[Env], Spec]) -> Callable[[Env], Spec]:
        CASES.append(
            Case(
                f"{command}/{name}",
                command,
                kind,
                what,
                expect,
                silent or "the bad input was taken as valid",
                fn,
                cost,
            )
        )
        return fn

    return deco


# ----------------------------------------------------------------- argument helpers
def synth_args(env: Env, out: Path | None = None, *extra: str) -> list[str]:
    return ["synth", *TINY_SYNTH, "--out", str(out or env.path("out")), *extra]


def train_args(env: Env, cfg: Path | None = None, out: Path | None = None, *extra: str) -> list:
    cfg = cfg or env.train_cfg(data__val_split="", max_steps=1)
    return ["train", "--config", str(cfg), "--out", str(out or env.path("out")), *extra]


def eval_args(
    env: Env,
    *extra: str,
    data: Path | None = None,
    split: Path | None = None,
    ckpt: Path | None = None,
    out: Path | None = None,
) -> list[str]:
    data = data or env.fx.world
    return [
        "evaluate",
        "--data",
        str(data),
        "--split",
        str(split or data / "test1_files.txt"),
        "--checkpoint",
        str(ckpt or env.fx.ckpt),
        "--out",
        str(out or env.path("out")),
        *EVAL,
        *extra,
    ]


def smooth_args(
    env: Env,
    *extra: str,
    data: Path | None = None,
    drive: str | None = None,
    ckpt: Path | None = None,
    out: Path | None = None,
    mode: str = "single",
    stop: int = 4,
) -> list[str]:
    return [
        "smooth",
        "--data",
        str(data or env.fx.world),
        "--drive",
        drive or env.fx.drive_test,
        "--checkpoint",
        str(ckpt or env.fx.ckpt),
        "--mode",
        mode,
        "--out",
        str(out or env.path("out")),
        *SMOOTH,
        f"stop={stop}",
        *extra,
    ]


def demo_args(
    env: Env,
    *extra: str,
    data: Path | None = None,
    drive: str | None = None,
    out: Path | None = None,
    frames: str = "3",
) -> list[str]:
    return [
        "demo",
        "--data",
        str(data or env.fx.world),
        "--drive",
        drive or env.fx.drive_test,
        "--checkpoint",
        str(env.fx.ckpt),
        "--frames",
        frames,
        "--out",
        str(out or env.path("out")),
        *DEMO,
        *extra,
    ]


def gt_path(fx: Fixtures) -> Path:
    return fx.world / "gt_poses" / f"{fx.drive_test}.txt"


def nothing_written(path: Path) -> Check:
    """On exit 0 the run must not have written anything there (used by clear_error cases)."""

    def check(res: Outcome) -> str | None:
        return f"exit 0 and {path} written" if path.exists() else "exit 0"

    return check


# ----------------------------------------------------------------- output checks
def _csv_rows(path: Path) -> int:
    return max(len(path.read_text().splitlines()) - 1, 0) if path.is_file() else -1


def eval_complete(out: Path, n: int) -> Check:
    """An evaluate folder with ``n`` per-frame rows and finite metrics."""

    def check(res: Outcome) -> str | None:
        m = out / "metrics.json"
        if not m.is_file():
            return "no metrics.json"
        try:
            doc = json.loads(m.read_text())
        except ValueError:
            return "metrics.json is not JSON"
        if doc.get("n_frames", n) != n and doc.get("n", n) != n:
            return f"metrics over {doc.get('n_frames') or doc.get('n')} frames, wanted {n}"
        rows = _csv_rows(out / "per_frame.csv")
        return None if rows == n else f"per_frame.csv has {rows} rows, wanted {n}"

    return check


def eval_state(out: Path) -> str | None:
    """After a kill or a failure: metrics.json only with a complete per_frame.csv and config
    (a folder holding INCOMPLETE is visibly not complete)."""
    if not (out / "metrics.json").is_file() or (out / "INCOMPLETE").exists():
        return None
    missing = [n for n in ("per_frame.csv", "config.yaml") if not (out / n).is_file()]
    return f"metrics.json without {', '.join(missing)}" if missing else None


def smooth_complete(out: Path, n: int, skipped: tuple[int, ...] = ()) -> Check:
    """A smooth folder of ``n`` frames (``skipped`` indices recorded as skipped)."""

    def check(res: Outcome) -> str | None:
        try:
            s = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError) as err:
            return f"summary.json: {err}"
        got = [f["index"] for f in s.get("frames_skipped", [])]
        if list(skipped) != got:
            return f"frames skipped {got}, wanted {list(skipped)}"
        if s.get("n_frames") != n - len(skipped):
            return f"n_frames {s.get('n_frames')}, wanted {n - len(skipped)}"
        for name in ("frames.csv", "trajectory.csv"):
            if _csv_rows(out / name) != n - len(skipped):
                return f"{name}: {_csv_rows(out / name)} rows"
        for name in ("trajectory_kitti.txt", "trajectory_tum.txt", "config.yaml"):
            if not (out / name).is_file():
                return f"no {name}"
        return None

    return check


def smooth_state(out: Path) -> str | None:
    """summary.json only with every other output, each with as many rows as frames (a folder
    holding INCOMPLETE is visibly not complete)."""
    p = out / "summary.json"
    if not p.is_file() or (out / "INCOMPLETE").exists():
        return None
    try:
        n = json.loads(p.read_text())["n_frames"]
    except (ValueError, KeyError) as err:
        return f"summary.json unreadable ({err})"
    for name in ("frames.csv", "trajectory.csv"):
        if _csv_rows(out / name) != n:
            return f"summary.json says {n} frames, {name} has {_csv_rows(out / name)} rows"
    return None


def world_state(out: Path) -> str | None:
    """A world folder: world.json only without the INCOMPLETE marker once complete."""
    if (out / "world.json").is_file() and not (out / "INCOMPLETE").exists():
        splits = [p for p in out.glob("*_files.txt")]
        if len(splits) < 4 or not (out / "tiles").is_dir():
            return "world.json without INCOMPLETE, but splits or tiles are missing"
    return None


def world_complete(out: Path) -> Check:
    def check(res: Outcome) -> str | None:
        if (out / "INCOMPLETE").exists():
            return "INCOMPLETE left"
        if not (out / "world.json").is_file():
            return "no world.json"
        return world_state(out)

    return check


def checkpoint_state(out: Path) -> str | None:
    """Every checkpoint in ``out`` is a whole zip archive (torch's format)."""
    for p in out.glob("*.pt"):
        try:
            with zipfile.ZipFile(p) as z:
                bad = z.testzip()
        except (OSError, zipfile.BadZipFile) as err:
            return f"{p.name} is not a whole checkpoint ({err})"
        if bad is not None:
            return f"{p.name}: corrupt member {bad}"
    return None


def train_complete(out: Path, step: int) -> Check:
    """A run that stopped at ``step``, each training step logged once, whole checkpoints."""

    def check(res: Outcome) -> str | None:
        if f"at step {step}" not in res.stdout:
            return f"did not stop at step {step}: {res.stdout.strip()[-200:]}"
        steps = []
        for line in (out / "log.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec.get("kind") == "train":
                steps.append(rec["step"])
        if steps != sorted(set(steps)) or (steps and steps[-1] != step):
            return f"log.jsonl training steps repeat, go back or stop short: {steps}"
        return checkpoint_state(out)

    return check


def file_exists(path: Path) -> Check:
    def check(res: Outcome) -> str | None:
        return None if path.is_file() and path.stat().st_size > 0 else f"no {path.name}"

    return check


def json_finite(path: Path, key: str) -> Check:
    def check(res: Outcome) -> str | None:
        try:
            v = json.loads(path.read_text())[key]
        except (OSError, ValueError, KeyError) as err:
            return f"{path.name}: {err}"
        ok = isinstance(v, (int, float)) and math.isfinite(v) and v > 0
        return None if ok else f"{key} = {v}"

    return check


def stdout_has(*words: str) -> Check:
    def check(res: Outcome) -> str | None:
        missing = [w for w in words if w not in res.stdout]
        return f"stdout lacks {missing}" if missing else None

    return check


def all_of(*checks: Check) -> Check:
    def check(res: Outcome) -> str | None:
        for c in checks:
            why = c(res)
            if why:
                return why
        return None

    return check


# ----------------------------------------------------------------- file breakers
def scan_with(path: Path, value: float) -> bytes:
    """The scan at ``path`` with the x of a few points set to ``value``."""
    data = bytearray(path.read_bytes())
    n = len(data) // 16
    for k in (0, n // 3, n // 2):
        struct.pack_into("<f", data, 16 * k, value)
    return bytes(data)


def truncated(path: Path, keep: float = 0.5, extra: int = 0) -> bytes:
    data = path.read_bytes()
    return data[: int(len(data) * keep) + extra]


GARBAGE = b"this is not what the program expects \x00\x01\x02 ###\n" * 3
BINARY = bytes(range(256)) * 4


def frame_file(
    fx: Fixtures, world: Path, sensor: str, index: int, drive: str | None = None
) -> Path:
    sub = {
        "image": ("image_02/data", "png"),
        "scan": ("velodyne_points/data", "bin"),
        "oxts": ("oxts/data", "txt"),
    }[sensor]
    return fx.drive_dir(world, drive) / sub[0] / f"{index:010d}.{sub[1]}"


def first_tile(world: Path) -> Path:
    return sorted((world / "tiles").rglob("*.png"))[0]


# =========================================================================== synth
for _name, _opts, _hint in [
    ("drives_zero", ["--drives", "0"], "--drives"),
    ("frames_huge", ["--frames", "1000000000"], "--frames"),
    ("size_negative", ["--size", "-50"], "--size"),
    ("size_nan", ["--size", "nan"], "--size"),
    ("size_huge", ["--size", "1e9"], "--size"),
    ("margin_negative", ["--margin", "-1"], "--margin"),
    ("margin_huge", ["--margin", "1e9"], "--margin"),
    ("seed_negative", ["--seed", "-1"], "--seed"),
    ("town_unknown", ["--town", "atlantis"], "atlantis"),
    ("test_town_unknown", ["--test-town", "atlantis"], "atlantis"),
    ("frames_not_a_number", ["--frames", "many"], "--frames"),
    ("size_not_a_number", ["--size", "big"], "--size"),
]:

    def _build(env: Env, opts: list[str] = _opts, hint: str = _hint) -> Spec:
        out = env.path("out")
        return Spec(synth_args(env, out, *opts), (hint,), check=nothing_written(out), timeout=120)

    _kind = "type" if "number" in _name or "unknown" in _name else "range"
    case(
        "synth",
        _name,
        _kind,
        f"synth {' '.join(_opts)}",
        "a world generated with a nonsense size or count",
    )(_build)


@case("synth", "out_is_a_file", "output", "--out names an existing file")
def _(env: Env) -> Spec:
    f = env.file("world.txt", "mine\n")
    return Spec(synth_args(env, f), (str(f),), guards=(f,))


@case("synth", "out_holds_user_files", "output", "--out is a folder holding the user's files")
def _(env: Env) -> Spec:
    out = env.path("mine")
    note = env.user_file(out)
    return Spec(synth_args(env, out), (str(out),), guards=(note,))


@case("synth", "out_holds_a_world", "output", "--out holds a world (no --force)")
def _(env: Env) -> Spec:
    w = env.world()
    return Spec(synth_args(env, w), (str(w),), guards=(w / "world.json", w / "test1_files.txt"))


@case(
    "synth",
    "force_keeps_user_file",
    "user_file",
    "--force into a folder with a user file",
    expect="ok",
    cost=2,
)
def _(env: Env) -> Spec:
    out = env.path("out")
    note = env.user_file(out)
    return Spec(
        synth_args(env, out, "--force"), guards=(note,), check=world_complete(out), timeout=400
    )


@case("synth", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(synth_args(env, ro / "w"), (str(ro),), timeout=200)


@case(
    "synth",
    "disk_full",
    "disk",
    "--out on a 2 MB file system (the world is ~5 MB)",
    cost=2,
    silent="a world that lacks files but looks complete",
)
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="mounting a tmpfs needs root")
    disk = env.mount("disk")
    out = disk / "w"
    return Spec(synth_args(env, out), (str(disk),), after=lambda: world_state(out), timeout=400)


@case(
    "synth",
    "sigkill_then_force",
    "kill",
    "SIGKILL while writing, then rerun with --force",
    expect="ok",
    cost=3,
    silent="the killed world looks complete",
)
def _(env: Env) -> Spec:
    out = env.path("out")

    def when(t: float) -> bool:
        return (out / "raw_data").is_dir() and t > 1

    def state() -> str | None:
        if not out.exists():
            return None
        if (out / "world.json").is_file() and not (out / "INCOMPLETE").exists():
            return "killed world has world.json and no INCOMPLETE marker"
        return None if (out / "INCOMPLETE").exists() else "killed world without INCOMPLETE"

    return Spec(
        synth_args(env, out),
        check=world_complete(out),
        kill=Kill(when, state, synth_args(env, out, "--force")),
        timeout=400,
    )


# =========================================================================== train
@case("train", "config_missing", "missing_file", "--config names no file")
def _(env: Env) -> Spec:
    cfg = env.path("none.yaml")
    return Spec(train_args(env, cfg), (str(cfg),), check=nothing_written(env.path("out")))


@case(
    "train",
    "config_empty",
    "empty_file",
    "an empty --config (defaults: data/KITTI)",
    silent="a training on the default dataset path",
)
def _(env: Env) -> Spec:
    cfg = env.file("empty.yaml", "")
    return Spec(train_args(env, cfg), ("data/KITTI", str(cfg)))


@case("train", "config_binary", "binary_file", "a binary --config")
def _(env: Env) -> Spec:
    cfg = env.file("bin.yaml", BINARY)
    return Spec(train_args(env, cfg), (str(cfg),))


@case("train", "config_garbage_yaml", "garbage_file", "--config is not valid YAML")
def _(env: Env) -> Spec:
    cfg = env.file("bad.yaml", "model: [1, 2\n  data: {{{\n")
    return Spec(train_args(env, cfg), (str(cfg),))


@case("train", "config_list", "garbage_file", "--config holds a YAML list, not a mapping")
def _(env: Env) -> Spec:
    cfg = env.file("list.yaml", "- 1\n- 2\n")
    return Spec(train_args(env, cfg), (str(cfg),))


@case("train", "config_unknown_key", "unknown_key", "a YAML key the config does not have")
def _(env: Env) -> Spec:
    cfg = env.train_cfg(data__val_split="", max_steps=1, learning_rate=0.1)
    return Spec(train_args(env, cfg), ("learning_rate",))


@case("train", "override_unknown_nested_key", "unknown_key", "override optim.momentum=0.9")
def _(env: Env) -> Spec:
    return Spec(train_args(env, None, None, "optim.momentum=0.9"), ("momentum",))


for _name, _ov, _key in [
    ("batch_size_zero", "batch_size=0", "batch_size"),
    ("batch_size_wrong_type", "batch_size=abc", "batch_size"),
    ("max_steps_negative", "max_steps=-3", "max_steps"),
    ("lr_negative", "optim.lr=-1", "optim.lr"),
    ("lr_nan", "optim.lr=.nan", "optim.lr"),
    ("grad_clip_negative", "optim.grad_clip=-1", "optim.grad_clip"),
    ("log_every_zero", "log_every=0", "log_every"),
    ("checkpoint_every_zero", "checkpoint_every=0", "checkpoint_every"),
    ("image_size_zero", "data.sample.image_size=[0,0]", "data.sample.image_size"),
    ("init_box_negative", "data.sample.init.lateral_m=-10", "lateral_m"),
    ("crop_smaller_than_search", "data.sample.sat_size_px=64", "sat_size_px"),
    ("max_depth_inf", "data.sample.max_depth_m=.inf", "max_depth_m"),
]:

    def _build(env: Env, ov: str = _ov, key: str = _key) -> Spec:
        out = env.path("out")
        return Spec(train_args(env, None, out, ov), (key,), check=nothing_written(out))

    _kind = "type" if "type" in _name else "range"
    case("train", _name, _kind, f"train {_ov}", "a run trained with a nonsense setting")(_build)


@case("train", "data_root_missing", "missing_file", "data.root names no folder")
def _(env: Env) -> Spec:
    root = env.path("nowhere")
    return Spec(train_args(env, env.train_cfg(root, data__val_split="", max_steps=1)), (str(root),))


@case("train", "split_missing", "missing_file", "data.train_split names no file")
def _(env: Env) -> Spec:
    cfg = env.train_cfg(
        data__train_split=str(env.path("none.txt")), data__val_split="", max_steps=1
    )
    return Spec(train_args(env, cfg), ("none.txt",))


@case("train", "split_empty", "empty_file", "an empty training split file")
def _(env: Env) -> Spec:
    split = env.file("empty.txt", "")
    cfg = env.train_cfg(data__train_split=str(split), data__val_split="", max_steps=1)
    return Spec(train_args(env, cfg), (str(split),))


@case("train", "split_binary", "binary_file", "a binary training split file")
def _(env: Env) -> Spec:
    split = env.file("bin.txt", BINARY)
    cfg = env.train_cfg(data__train_split=str(split), data__val_split="", max_steps=1)
    return Spec(train_args(env, cfg), (str(split),))


@case("train", "corrupt_image", "truncated_file", "a truncated training image")
def _(env: Env) -> Spec:
    w = env.world()
    img = env.replace(
        frame_file(env.fx, w, "image", 3, env.fx.drive_train),
        truncated(frame_file(env.fx, env.fx.world, "image", 3, env.fx.drive_train), 0.0, 60),
    )
    key = f"{env.fx.date}/{env.fx.drive_train}/{3:010d}.png"
    split = env.file("split.txt", f"{key}\n{key}\n")
    cfg = env.train_cfg(w, data__train_split=str(split), data__val_split="", max_steps=1)
    return Spec(train_args(env, cfg), (str(img),))


@case(
    "train",
    "scan_nan_points",
    "garbage_file",
    "a training scan with NaN points",
    silent="a training step on NaN points (NaN loss or weights)",
)
def _(env: Env) -> Spec:
    w = env.world()
    scan = frame_file(env.fx, w, "scan", 3, env.fx.drive_train)
    env.replace(
        scan, scan_with(frame_file(env.fx, env.fx.world, "scan", 3, env.fx.drive_train), math.nan)
    )
    key = f"{env.fx.date}/{env.fx.drive_train}/{3:010d}.png"
    split = env.file("split.txt", f"{key}\n{key}\n")
    cfg = env.train_cfg(w, data__train_split=str(split), data__val_split="", max_steps=1)
    return Spec(train_args(env, cfg), (str(scan),))


@case("train", "incomplete_world", "partial_input", "data.root holds an INCOMPLETE marker")
def _(env: Env) -> Spec:
    w = env.world()
    env.file("world/INCOMPLETE", "killed\n")
    return Spec(train_args(env, env.train_cfg(w, data__val_split="", max_steps=1)), ("INCOMPLETE",))


@case("train", "init_weights_garbage", "garbage_file", "init_weights is a text file")
def _(env: Env) -> Spec:
    bad = env.file("init.pt", GARBAGE)
    return Spec(
        train_args(env, env.train_cfg(init_weights=str(bad), data__val_split="", max_steps=1)),
        (str(bad),),
    )


@case("train", "out_is_a_file", "output", "--out names an existing file")
def _(env: Env) -> Spec:
    f = env.file("run.txt", "mine\n")
    return Spec(train_args(env, None, f), (str(f),), guards=(f,))


@case(
    "train",
    "out_holds_a_run",
    "output",
    "--out holds a run (no --resume, no --force)",
    silent="the earlier run's checkpoints replaced",
)
def _(env: Env) -> Spec:
    out = env.copy(env.fx.ckpt.parent, "run")
    return Spec(train_args(env, None, out), (str(out),), guards=(out,))


@case("train", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(train_args(env, None, ro / "run"), (str(ro),))


@case(
    "train",
    "force_keeps_user_file",
    "user_file",
    "--force over a run with a user file",
    expect="ok",
    cost=2,
)
def _(env: Env) -> Spec:
    out = env.copy(env.fx.ckpt.parent, "run")
    note = env.user_file(out)
    return Spec(train_args(env, None, out, "--force"), guards=(note,), check=train_complete(out, 1))


@case("train", "resume_truncated_last", "truncated_file", "--resume from a truncated last.pt")
def _(env: Env) -> Spec:
    out = env.copy(env.fx.ckpt.parent, "run")
    last = env.replace(out / "last.pt", truncated(env.fx.ckpt, 0.5))
    return Spec(train_args(env, None, out, "--resume"), (str(last),))


@case(
    "train",
    "resume_without_run",
    "missing_file",
    "--resume into an empty folder",
    silent="a new run started in place of the one to resume",
)
def _(env: Env) -> Spec:
    out = env.path("out")
    out.mkdir()
    return Spec(train_args(env, None, out, "--resume"), (str(out), "last.pt"))


@case(
    "train",
    "disk_full",
    "disk",
    "--out on a 2 MB file system (a checkpoint is ~10 MB)",
    cost=2,
    silent="a checkpoint cut short that looks whole",
)
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="mounting a tmpfs needs root")
    disk = env.mount("disk")
    out = disk / "run"
    return Spec(train_args(env, None, out), (str(disk),), after=lambda: checkpoint_state(out))


@case(
    "train",
    "sigkill_then_resume",
    "kill",
    "SIGKILL mid-run, then --resume",
    expect="ok",
    cost=5,
    silent="the resumed run repeats or skips steps",
)
def _(env: Env) -> Spec:
    out = env.path("run")
    cfg = env.train_cfg(data__val_split="", max_steps=8)

    def when(t: float) -> bool:
        log = out / "log.jsonl"
        return (out / "last.pt").is_file() and log.is_file() and len(log.read_text().split()) >= 2

    return Spec(
        train_args(env, cfg, out),
        check=train_complete(out, 8),
        timeout=600,
        kill=Kill(when, lambda: checkpoint_state(out), train_args(env, cfg, out, "--resume")),
    )


# =========================================================================== evaluate
@case("evaluate", "checkpoint_missing", "missing_file", "--checkpoint names no file")
def _(env: Env) -> Spec:
    ck = env.path("none.pt")
    return Spec(eval_args(env, ckpt=ck), (str(ck),))


@case("evaluate", "checkpoint_empty", "empty_file", "an empty --checkpoint")
def _(env: Env) -> Spec:
    ck = env.file("empty.pt", b"")
    return Spec(eval_args(env, ckpt=ck), (str(ck),))


@case("evaluate", "checkpoint_truncated", "truncated_file", "a truncated --checkpoint")
def _(env: Env) -> Spec:
    ck = env.file("cut.pt", truncated(env.fx.ckpt, 0.5))
    return Spec(eval_args(env, ckpt=ck), (str(ck),))


@case("evaluate", "checkpoint_garbage", "garbage_file", "a text file as --checkpoint")
def _(env: Env) -> Spec:
    ck = env.file("text.pt", GARBAGE)
    return Spec(eval_args(env, ckpt=ck), (str(ck),))


@case("evaluate", "split_missing", "missing_file", "--split names no file")
def _(env: Env) -> Spec:
    split = env.path("none.txt")
    return Spec(eval_args(env, split=split), ("none.txt",))


@case("evaluate", "split_empty", "empty_file", "an empty --split")
def _(env: Env) -> Spec:
    split = env.file("empty.txt", "")
    return Spec(eval_args(env, split=split), (str(split),))


@case("evaluate", "split_binary", "binary_file", "a binary --split")
def _(env: Env) -> Spec:
    split = env.file("bin.txt", BINARY)
    return Spec(eval_args(env, split=split), (str(split),))


@case("evaluate", "split_garbage_line", "garbage_file", "a split line that is no frame")
def _(env: Env) -> Spec:
    split = env.file("bad.txt", "hello world\n")
    return Spec(eval_args(env, split=split), (f"{split}:1",))


def _test_line(fx: Fixtures, index: int = 0) -> str:
    lines = (fx.world / "test1_files.txt").read_text().splitlines()
    return lines[index].split()[0]


for _name, _vals in [
    ("split_offset_out_of_range", "5 0.2 -0.3"),
    ("split_offset_nan", "nan 0 0"),
    ("split_offset_not_a_number", "a b c"),
]:

    def _build(env: Env, vals: str = _vals) -> Spec:
        split = env.file("split.txt", f"{_test_line(env.fx)} {vals}\n")
        return Spec(
            eval_args(env, split=split), (f"{split}:1",), check=nothing_written(env.path("out"))
        )

    case(
        "evaluate",
        _name,
        "range" if "range" in _name else "garbage_file",
        f"a split line with offsets {_vals} (allowed: [-1, 1])",
        "a prior up to 100 m / 50 deg off reported as a test result",
    )(_build)


@case("evaluate", "split_path_traversal", "garbage_file", "a split line leaving the root")
def _(env: Env) -> Spec:
    split = env.file("split.txt", "2030_01_18/../../../etc/passwd.png\n")
    return Spec(eval_args(env, split=split), (f"{split}:1",))


@case("evaluate", "split_frame_not_on_disk", "missing_file", "a split line of a missing frame")
def _(env: Env) -> Spec:
    split = env.file("split.txt", f"{env.fx.date}/{env.fx.drive_test}/0000009999.png\n")
    return Spec(eval_args(env, split=split), (f"{split}:1",))


@case("evaluate", "data_missing", "missing_file", "--data names no folder")
def _(env: Env) -> Spec:
    data = env.path("nowhere")
    return Spec(eval_args(env, data=data, split=env.fx.world / "test1_files.txt"), (str(data),))


for _name, _opt, _val in [
    ("init_lateral_negative", "--init-lateral", "-5"),
    ("init_lateral_nan", "--init-lateral", "nan"),
    ("init_yaw_huge", "--init-yaw", "1e9"),
    ("init_lateral_not_a_number", "--init-lateral", "ten"),
]:

    def _build(env: Env, opt: str = _opt, val: str = _val) -> Spec:
        # a split without offsets: the priors are drawn from the --init-* box
        split = env.file("split.txt", "\n".join(_test_line(env.fx, k) for k in range(2)) + "\n")
        return Spec(
            eval_args(env, opt, val, split=split), (opt,), check=nothing_written(env.path("out"))
        )

    case(
        "evaluate",
        _name,
        "type" if "number" in _name else "range",
        f"evaluate {_opt} {_val}",
        "priors drawn from a nonsense box reported as a test result",
    )(_build)


for _name, _ov, _key in [
    ("max_frames_zero", "max_frames=0", "max_frames"),
    ("batch_size_zero", "batch_size=0", "batch_size"),
    ("n_points_zero", "sample.n_points=0", "sample.n_points"),
    ("offset_scale_negative", "options.offset_scale=[-20,20,10]", "offset_scale"),
    ("unknown_key", "bogus=1", "bogus"),
    ("max_frames_wrong_type", "max_frames=abc", "max_frames"),
]:

    def _build(env: Env, ov: str = _ov, key: str = _key) -> Spec:
        return Spec(eval_args(env, ov), (key,), check=nothing_written(env.path("out")))

    _kind = "unknown_key" if "unknown" in _name else "type" if "type" in _name else "range"
    case("evaluate", _name, _kind, f"evaluate {_ov}", "a result of a nonsense setting")(_build)


def _eval_broken(sensor: str, make: Callable[[Path], bytes], what: str, kind: str) -> None:
    def build(env: Env) -> Spec:
        w = env.world()
        path = frame_file(env.fx, w, sensor, 1)
        env.replace(path, make(frame_file(env.fx, env.fx.world, sensor, 1)))
        return Spec(eval_args(env, data=w), (str(path),), check=nothing_written(env.path("out")))

    case(
        "evaluate",
        f"{sensor}_{kind}",
        kind if kind != "nan" else "garbage_file",
        what,
        "a frame of broken data counted as a result",
    )(build)


_eval_broken(
    "image", lambda p: truncated(p, 0.0, 60), "an image cut after its header", "truncated_file"
)
_eval_broken("scan", lambda p: truncated(p, 0.5, 3), "a scan cut mid-record", "truncated_file")
_eval_broken("scan", lambda p: scan_with(p, math.nan), "a scan with NaN points", "nan")
_eval_broken("scan", lambda p: scan_with(p, math.inf), "a scan with inf points", "inf")
_eval_broken("oxts", lambda p: GARBAGE, "an OXTS packet of garbage", "garbage_file")


@case("evaluate", "oxts_nan_pose", "garbage_file", "an OXTS packet with a NaN latitude")
def _(env: Env) -> Spec:
    w = env.world()
    path = frame_file(env.fx, w, "oxts", 1)
    vals = frame_file(env.fx, env.fx.world, "oxts", 1).read_text().split()
    env.replace(path, " ".join(["nan", *vals[1:]]) + "\n")
    return Spec(eval_args(env, data=w), (str(path),))


@case("evaluate", "calib_garbage", "garbage_file", "calib_cam_to_cam.txt of garbage")
def _(env: Env) -> Spec:
    w = env.world()
    path = env.replace(w / "raw_data" / env.fx.date / "calib_cam_to_cam.txt", GARBAGE)
    return Spec(eval_args(env, data=w), (str(path),))


@case("evaluate", "calib_missing", "missing_file", "calib_velo_to_cam.txt removed")
def _(env: Env) -> Spec:
    w = env.world()
    path = w / "raw_data" / env.fx.date / "calib_velo_to_cam.txt"
    path.unlink()
    return Spec(eval_args(env, data=w), (str(path),))


@case("evaluate", "timestamps_garbage", "garbage_file", "image_02/timestamps.txt of garbage")
def _(env: Env) -> Spec:
    w = env.world()
    path = env.replace(env.fx.drive_dir(w) / "image_02" / "timestamps.txt", GARBAGE)
    return Spec(eval_args(env, data=w), (str(path),))


@case(
    "evaluate",
    "tiles_garbage",
    "garbage_file",
    "every satellite tile replaced by garbage",
    silent="a fix computed on an unreadable satellite image",
)
def _(env: Env) -> Spec:
    w = env.world()
    tiles = sorted((w / "tiles").rglob("*.png"))
    for t in tiles:
        env.replace(t, GARBAGE)
    return Spec(eval_args(env, data=w), tuple(str(t) for t in tiles))


@case("evaluate", "tiles_missing", "missing_file", "the satellite tile folder removed")
def _(env: Env) -> Spec:
    w = env.world()
    shutil.rmtree(w / "tiles")
    return Spec(eval_args(env, data=w), (str(w / "tiles"),))


@case("evaluate", "incomplete_world", "partial_input", "--data holds an INCOMPLETE marker")
def _(env: Env) -> Spec:
    w = env.world()
    env.file("world/INCOMPLETE", "killed\n")
    return Spec(eval_args(env, data=w), ("INCOMPLETE",))


@case("evaluate", "out_is_a_file", "output", "--out names an existing file")
def _(env: Env) -> Spec:
    f = env.file("out.txt", "mine\n")
    return Spec(eval_args(env, out=f), (str(f),), guards=(f,))


@case("evaluate", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(eval_args(env, out=ro / "ev"), (str(ro),))


@case("evaluate", "out_keeps_user_file", "user_file", "--out holds a user file", expect="ok")
def _(env: Env) -> Spec:
    out = env.path("out")
    note = env.user_file(out)
    return Spec(eval_args(env, out=out), guards=(note,), check=eval_complete(out, 2))


@case(
    "evaluate",
    "out_holds_a_smooth_run",
    "output",
    "--out holds a smooth run",
    silent="the smooth run's config.yaml replaced by the evaluation's",
)
def _(env: Env) -> Spec:
    out = env.copy(env.fx.smooth_run, "smooth_run")
    return Spec(eval_args(env, out=out), (str(out),), guards=(out,))


@case(
    "evaluate",
    "out_holds_an_evaluation",
    "output",
    "--out holds an earlier evaluation",
    expect="ok",
    silent="",
)
def _(env: Env) -> Spec:
    out = env.copy(env.fx.eval_run, "eval_run")
    return Spec(eval_args(env, out=out), check=eval_complete(out, 2))


@case(
    "evaluate",
    "disk_full",
    "disk",
    "--out on a full disk (room for metrics.json only)",
    silent="metrics.json written, per_frame.csv not: looks complete",
)
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="mounting a tmpfs needs root")
    room = (env.fx.eval_run / "metrics.json").stat().st_size
    disk = env.full_disk(free=4096 * (room // 4096 + 1))
    out = disk / "ev"
    return Spec(eval_args(env, out=out), (str(disk),), after=lambda: eval_state(out))


@case(
    "evaluate",
    "sigkill_then_rerun",
    "kill",
    "SIGKILL mid-run, then the same command",
    expect="ok",
    cost=4,
    silent="the killed run's folder looks complete",
)
def _(env: Env) -> Spec:
    out = env.path("out")
    args = eval_args(env, "max_frames=6", out=out)
    return Spec(
        args,
        check=eval_complete(out, 6),
        timeout=500,
        kill=Kill(lambda t: t > 16, lambda: eval_state(out), args),
    )


# =========================================================================== smooth
@case("smooth", "drive_missing", "missing_file", "--drive names no drive")
def _(env: Env) -> Spec:
    return Spec(smooth_args(env, drive=f"{env.fx.date}_drive_0099_sync"), ("drive_0099",))


@case("smooth", "drive_garbage", "type", "--drive is not a drive name")
def _(env: Env) -> Spec:
    return Spec(smooth_args(env, drive="my holiday"), ("my holiday",))


@case("smooth", "mode_unknown", "type", "--mode fast")
def _(env: Env) -> Spec:
    return Spec(smooth_args(env, mode="fast"), ("fast",))


@case("smooth", "config_missing", "missing_file", "--config names no file")
def _(env: Env) -> Spec:
    cfg = env.path("none.yaml")
    return Spec(smooth_args(env, "--config", str(cfg)), (str(cfg),))


@case("smooth", "config_unknown_key", "unknown_key", "a YAML config with an unknown section")
def _(env: Env) -> Spec:
    cfg = env.file("smooth.yaml", "fusion:\n  fixes:\n    cov_scale: 2\n")
    return Spec(smooth_args(env, "--config", str(cfg)), ("fixes",))


@case("smooth", "config_truncated", "truncated_file", "a YAML config cut mid-line")
def _(env: Env) -> Spec:
    cfg = env.file("smooth.yaml", "fusion:\n  fix:\n    cov_scale: [1,\n")
    return Spec(smooth_args(env, "--config", str(cfg)), (str(cfg),))


for _name, _ov, _key in [
    ("unknown_key", "kiss.bogus=1", "bogus"),
    ("stop_wrong_type", "stop=abc", "stop"),
    ("start_beyond_drive", "start=1000", "start"),
    ("step_zero", "step=0", "step"),
    ("odom_sigma_negative", "fusion.odom.sigma_xy_m=-1", "fusion.odom.sigma_xy_m"),
    ("odom_sigma_inf", "fusion.odom.cv_sigma_xy_m=.inf", "fusion.odom.cv_sigma_xy_m"),
    ("gate_chi2_negative", "fusion.fix.gate_chi2=-1", "fusion.fix.gate_chi2"),
    ("robust_unknown", "fusion.fix.robust=fancy", "fusion.fix.robust"),
    ("sat_cache_zero", "sat_cache_windows=0", "sat_cache_windows"),
    ("sat_window_step_zero", "sat_window_step_px=0", "sat_window_step_px"),
    ("sat_zoom_huge", "sat_zoom=99", "sat_zoom"),
    ("sat_scale_zero", "sat_scale=0", "sat_scale"),
    ("outage_reversed", "outages_s=[[5,1]]", "outages_s"),
    ("outage_nan", "outages_s=[[.nan,1]]", "outages_s"),
    ("outlier_range_negative", "fix_outlier_range_m=[-5,30]", "fix_outlier_range_m"),
    ("image_size_zero", "sample.image_size=[0,32]", "sample.image_size"),
    ("init_yaw_negative", "sample.init.yaw_deg=-30", "yaw_deg"),
    ("search_window_larger_than_crop", "model.search.window_m=40", "window_m"),
    ("device_unknown", "device=tpu", "device"),
]:

    def _build(env: Env, ov: str = _ov, key: str = _key) -> Spec:
        return Spec(smooth_args(env, ov), (key,), check=nothing_written(env.path("out")))

    _kind = "unknown_key" if "unknown" in _name else "type" if "type" in _name else "range"
    case("smooth", _name, _kind, f"smooth {_ov}", "a trajectory of a nonsense setting")(_build)


@case(
    "smooth",
    "scan_nan_points",
    "garbage_file",
    "a scan with NaN points (skipped, bridged)",
    expect="ok",
    silent="NaN points fed to the odometry or the fix",
)
def _(env: Env) -> Spec:
    w = env.world()
    path = frame_file(env.fx, w, "scan", 2)
    env.replace(path, scan_with(frame_file(env.fx, env.fx.world, "scan", 2), math.nan))
    out = env.path("out")
    return Spec(smooth_args(env, data=w, out=out), check=smooth_complete(out, 4, (2,)))


@case(
    "smooth",
    "scan_inf_points",
    "garbage_file",
    "a scan with inf points (skipped, bridged)",
    expect="ok",
    silent="inf points fed to the odometry or the fix",
)
def _(env: Env) -> Spec:
    w = env.world()
    path = frame_file(env.fx, w, "scan", 2)
    env.replace(path, scan_with(frame_file(env.fx, env.fx.world, "scan", 2), math.inf))
    out = env.path("out")
    return Spec(smooth_args(env, data=w, out=out), check=smooth_complete(out, 4, (2,)))


@case(
    "smooth",
    "image_truncated",
    "truncated_file",
    "an image cut after its header (skipped)",
    expect="ok",
    silent="",
)
def _(env: Env) -> Spec:
    w = env.world()
    path = frame_file(env.fx, w, "image", 2)
    env.replace(path, truncated(frame_file(env.fx, env.fx.world, "image", 2), 0.0, 60))
    out = env.path("out")
    return Spec(smooth_args(env, data=w, out=out), check=smooth_complete(out, 4, (2,)))


@case(
    "smooth",
    "oxts_garbage",
    "garbage_file",
    "an OXTS packet of garbage (skipped)",
    expect="ok",
    silent="",
)
def _(env: Env) -> Spec:
    w = env.world()
    env.replace(frame_file(env.fx, w, "oxts", 2), GARBAGE)
    out = env.path("out")
    return Spec(smooth_args(env, data=w, out=out), check=smooth_complete(out, 4, (2,)))


@case(
    "smooth",
    "all_scans_truncated",
    "truncated_file",
    "every scan of the drive cut short",
    silent="a trajectory without a single readable frame",
)
def _(env: Env) -> Spec:
    w = env.world()
    for k in range(10):
        src = frame_file(env.fx, env.fx.world, "scan", k)
        env.replace(frame_file(env.fx, w, "scan", k), truncated(src, 0.5, 3))
    return Spec(smooth_args(env, data=w), (str(env.fx.drive_dir(w)), env.fx.drive_test))


@case("smooth", "timestamps_missing", "missing_file", "every timestamps.txt of the drive removed")
def _(env: Env) -> Spec:
    w = env.world()
    for p in env.fx.drive_dir(w).rglob("timestamps*.txt"):
        p.unlink()
    return Spec(smooth_args(env, data=w), (str(env.fx.drive_dir(w)),))


@case(
    "smooth",
    "tiles_garbage",
    "garbage_file",
    "every satellite tile replaced by garbage",
    silent="fixes computed on unreadable satellite images",
)
def _(env: Env) -> Spec:
    w = env.world()
    tiles = sorted((w / "tiles").rglob("*.png"))
    for t in tiles:
        env.replace(t, GARBAGE)
    return Spec(smooth_args(env, data=w), tuple(str(t) for t in tiles))


@case(
    "smooth",
    "tile_truncated",
    "truncated_file",
    "one satellite tile cut in half",
    silent="a fix computed on half an image",
)
def _(env: Env) -> Spec:
    w = env.world()
    tiles = sorted((w / "tiles").rglob("*.png"))
    for t in tiles:
        env.replace(t, truncated(env.fx.world / t.relative_to(w), 0.5))
    return Spec(smooth_args(env, data=w), tuple(str(t) for t in tiles))


@case("smooth", "checkpoint_garbage", "garbage_file", "a text file as --checkpoint")
def _(env: Env) -> Spec:
    ck = env.file("text.pt", GARBAGE)
    return Spec(smooth_args(env, ckpt=ck), (str(ck),))


@case("smooth", "calibration_garbage", "garbage_file", "calibration= a binary file")
def _(env: Env) -> Spec:
    cal = env.file("calib.json", BINARY)
    return Spec(smooth_args(env, f"calibration={cal}"), (str(cal),))


@case("smooth", "calibration_negative_scale", "range", "calibration= a cov_scale of -3")
def _(env: Env) -> Spec:
    cal = env.file("calib.json", '{"cov_scale": -3}\n')
    return Spec(smooth_args(env, f"calibration={cal}"), (str(cal),))


@case("smooth", "incomplete_world", "partial_input", "--data holds an INCOMPLETE marker")
def _(env: Env) -> Spec:
    w = env.world()
    env.file("world/INCOMPLETE", "killed\n")
    return Spec(smooth_args(env, data=w), ("INCOMPLETE",))


@case("smooth", "out_is_a_file", "output", "--out names an existing file")
def _(env: Env) -> Spec:
    f = env.file("out.txt", "mine\n")
    return Spec(smooth_args(env, out=f), (str(f),), guards=(f,))


@case("smooth", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(smooth_args(env, out=ro / "sm"), (str(ro),))


@case("smooth", "out_keeps_user_file", "user_file", "--out holds a user file", expect="ok")
def _(env: Env) -> Spec:
    out = env.path("out")
    note = env.user_file(out)
    return Spec(smooth_args(env, out=out), guards=(note,), check=smooth_complete(out, 4))


@case(
    "smooth",
    "out_holds_a_training_run",
    "output",
    "--out holds a training run",
    silent="the training's config.yaml replaced by the smooth run's",
)
def _(env: Env) -> Spec:
    out = env.copy(env.fx.ckpt.parent, "run")
    return Spec(smooth_args(env, out=out), (str(out),), guards=(out,))


@case(
    "smooth",
    "disk_full",
    "disk",
    "--out on a full disk (room for two of the files)",
    silent="summary.json without its frames.csv / trajectory.csv",
)
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="mounting a tmpfs needs root")
    disk = env.full_disk(free=3 * 4096)
    out = disk / "sm"
    return Spec(smooth_args(env, out=out), (str(disk),), after=lambda: smooth_state(out))


@case(
    "smooth",
    "sigkill_then_rerun",
    "kill",
    "SIGKILL mid-run, then the same command (with --resume where smooth has it)",
    expect="ok",
    cost=4,
    silent="the killed run's folder looks complete",
)
def _(env: Env) -> Spec:
    out = env.path("out")
    resume = "--resume" in env.fx.smooth_help
    extra = ["checkpoint_every_frames=2"] if "checkpoint_every_frames" in env.fx.smooth_keys else []
    args = smooth_args(env, *extra, out=out, stop=8)
    rerun = [*args, "--resume"] if resume else args

    def when(t: float) -> bool:
        return (out / "progress.npz").is_file() if extra else t > 15

    return Spec(
        args,
        check=smooth_complete(out, 8),
        timeout=500,
        kill=Kill(when, lambda: smooth_state(out), rerun),
    )


# =========================================================================== demo
for _name, _extra, _key in [
    ("frames_one", ["--frames", "1"], "frames"),
    ("frames_negative", ["--frames", "-5"], "frames"),
    ("start_negative", ["start=-1"], "start"),
    ("frame_figures_negative", ["frame_figures=-1"], "frame_figures"),
    ("plot_dpi_zero", ["plot_dpi=0"], "plot_dpi"),
    ("plot_dpi_nan", ["plot_dpi=.nan"], "plot_dpi"),
    ("size_negative", ["size_m=-400"], "size_m"),
    ("unknown_key", ["colour=red"], "colour"),
    ("smooth_sets_mode", ["smooth.mode=single"], "smooth.mode"),
]:

    def _build(env: Env, extra: list[str] = _extra, key: str = _key) -> Spec:
        frames = extra[1] if extra[0] == "--frames" else "3"
        rest = [] if extra[0] == "--frames" else extra
        return Spec(
            demo_args(env, *rest, frames=frames), (key,), check=nothing_written(env.path("out"))
        )

    _kind = "unknown_key" if "unknown" in _name else "range"
    case("demo", _name, _kind, f"demo {' '.join(_extra)}", "a report of a nonsense setting")(_build)


@case("demo", "data_is_a_file", "output", "--data names a file (no --drive: a world goes there)")
def _(env: Env) -> Spec:
    f = env.file("data.txt", "mine\n")
    args = demo_args(env, data=f)
    i = args.index("--drive")
    return Spec(args[:i] + args[i + 2 :], (str(f),), guards=(f,))


@case(
    "demo",
    "data_holds_other_world",
    "user_file",
    "--data holds another world and user files",
    silent="the user's world replaced by a demo world",
)
def _(env: Env) -> Spec:
    w = env.world()
    note = env.user_file(w)
    args = demo_args(env, data=w)
    i = args.index("--drive")
    return Spec(args[:i] + args[i + 2 :], (str(w),), guards=(w / "world.json", note))


@case("demo", "drive_missing", "missing_file", "--drive names no drive of --data")
def _(env: Env) -> Spec:
    return Spec(demo_args(env, drive=f"{env.fx.date}_drive_0099_sync"), ("drive_0099",))


@case("demo", "checkpoint_garbage", "garbage_file", "a text file as --checkpoint")
def _(env: Env) -> Spec:
    ck = env.file("text.pt", GARBAGE)
    args = demo_args(env)
    args[args.index("--checkpoint") + 1] = str(ck)
    return Spec(args, (str(ck),))


@case("demo", "incomplete_world", "partial_input", "--data holds an INCOMPLETE marker")
def _(env: Env) -> Spec:
    w = env.world()
    env.file("world/INCOMPLETE", "killed\n")
    return Spec(demo_args(env, data=w), ("INCOMPLETE",))


@case("demo", "out_is_a_file", "output", "--out names an existing file")
def _(env: Env) -> Spec:
    f = env.file("out.txt", "mine\n")
    return Spec(demo_args(env, out=f), (str(f),), guards=(f,))


@case("demo", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(demo_args(env, out=ro / "demo"), (str(ro),))


@case("demo", "out_keeps_user_file", "user_file", "--out holds a user file", expect="ok", cost=3)
def _(env: Env) -> Spec:
    out = env.path("out")
    note = env.user_file(out)
    return Spec(
        demo_args(env, out=out),
        guards=(note,),
        check=file_exists(out / "latest" / "summary.json"),
        timeout=400,
    )


# =========================================================================== plot
@case("plot", "run_missing", "missing_file", "--run names no folder")
def _(env: Env) -> Spec:
    run = env.path("none")
    return Spec(["plot", "--run", str(run)], (str(run),))


@case("plot", "run_empty", "empty_file", "--run is an empty folder")
def _(env: Env) -> Spec:
    run = env.path("empty")
    run.mkdir()
    return Spec(["plot", "--run", str(run)], (str(run),))


@case("plot", "summary_garbage", "garbage_file", "a smooth folder whose summary.json is garbage")
def _(env: Env) -> Spec:
    run = env.copy(env.fx.smooth_run, "run")
    env.replace(run / "summary.json", GARBAGE)
    return Spec(["plot", "--run", str(run)], (str(run),))


@case(
    "plot",
    "frames_truncated",
    "truncated_file",
    "a smooth folder with frames.csv cut mid-row",
    silent="plots of half a drive",
)
def _(env: Env) -> Spec:
    run = env.copy(env.fx.smooth_run, "run")
    path = env.replace(run / "frames.csv", truncated(env.fx.smooth_run / "frames.csv", 0.6))
    return Spec(["plot", "--run", str(run)], (str(path),))


@case("plot", "frames_missing", "missing_file", "a smooth folder without frames.csv")
def _(env: Env) -> Spec:
    run = env.copy(env.fx.smooth_run, "run")
    (run / "frames.csv").unlink()
    return Spec(["plot", "--run", str(run)], ("frames.csv",))


@case("plot", "killed_smooth_run", "partial_input", "a smooth folder without summary.json")
def _(env: Env) -> Spec:
    run = env.copy(env.fx.smooth_run, "run")
    (run / "summary.json").unlink()
    return Spec(["plot", "--run", str(run)], ("summary.json", str(run)))


@case("plot", "demo_summary_truncated", "truncated_file", "a demo folder, summary.json cut short")
def _(env: Env) -> Spec:
    run = env.copy(env.fx.demo_run, "demo")
    env.replace(run / "summary.json", truncated(env.fx.demo_run / "summary.json", 0.5))
    return Spec(["plot", "--run", str(run)], (str(run),))


@case(
    "plot",
    "demo_run_folder_missing",
    "partial_input",
    "a demo folder without its offline run",
    silent="a report that silently drops a run",
)
def _(env: Env) -> Spec:
    run = env.copy(env.fx.demo_run, "demo")
    shutil.rmtree(run / "offline")
    return Spec(["plot", "--run", str(run)], ("offline",))


for _name, _val in [
    ("dpi_zero", "0"),
    ("dpi_nan", "nan"),
    ("dpi_huge", "1e6"),
    ("dpi_not_a_number", "high"),
]:

    def _build(env: Env, val: str = _val) -> Spec:
        run = env.copy(env.fx.smooth_run, "run")
        return Spec(["plot", "--run", str(run), "--dpi", val], ("--dpi",))

    case(
        "plot",
        _name,
        "type" if "number" in _name else "range",
        f"plot --dpi {_val}",
        "plots drawn at a nonsense resolution (or a memory blow-up)",
    )(_build)


@case("plot", "smooth_run", "valid", "a smooth folder (valid)", expect="ok", silent="")
def _(env: Env) -> Spec:
    run = env.copy(env.fx.smooth_run, "run")
    note = env.user_file(run / "plots")
    return Spec(["plot", "--run", str(run)], guards=(note,), check=file_exists(run / "report.html"))


@case("plot", "run_read_only", "output", "a smooth folder on a read-only file system")
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="a read-only mount needs root")
    disk = env.mount("ro", "4m")
    shutil.copytree(env.fx.smooth_run, disk / "run")
    subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
    return Spec(["plot", "--run", str(disk / "run")], (str(disk),))


# =========================================================================== drift
def drift_args(fx: Fixtures, est: Path, *extra: str, gt: Path | None = None) -> list[str]:
    return ["drift", "--gt", str(gt or gt_path(fx)), "--est", str(est), *extra]


@case("drift", "valid", "valid", "the smooth run against the truth", expect="ok", silent="")
def _(env: Env) -> Spec:
    out = env.path("drift.json")
    return Spec(
        drift_args(env.fx, env.fx.smooth_run / "trajectory_kitti.txt", "--out", str(out)),
        check=file_exists(out),
    )


@case("drift", "gt_missing", "missing_file", "--gt names no file")
def _(env: Env) -> Spec:
    gt = env.path("none.txt")
    return Spec(drift_args(env.fx, env.fx.smooth_run / "trajectory_kitti.txt", gt=gt), (str(gt),))


for _name, _data, _kind in [
    ("est_empty", b"", "empty_file"),
    ("est_binary", BINARY, "binary_file"),
    ("est_garbage", b"one two three\nfour five six\n", "garbage_file"),
    ("est_nan", None, "range"),
    ("est_truncated_line", None, "truncated_file"),
    ("est_single_pose", None, "range"),
]:

    def _build(env: Env, data: bytes | None = _data, name: str = _name) -> Spec:
        src = (env.fx.smooth_run / "trajectory_kitti.txt").read_text().splitlines()
        if name == "est_nan":
            data = ("\n".join(src[:3] + [" ".join(["nan"] * 12)] + src[4:]) + "\n").encode()
        elif name == "est_truncated_line":
            data = ("\n".join(src[:-1]) + "\n" + src[-1][: len(src[-1]) // 2]).encode()
        elif name == "est_single_pose":
            data = (src[0] + "\n").encode()
        est = env.file("est.txt", data or b"")
        return Spec(drift_args(env.fx, est), (str(est),))

    case(
        "drift",
        _name,
        _kind,
        f"--est: {_name.removeprefix('est_').replace('_', ' ')}",
        "drift numbers of a broken trajectory",
    )(_build)


@case(
    "drift",
    "est_length_differs",
    "range",
    "--est with fewer poses than --gt (not TUM)",
    silent="ATE of trajectories paired pose by pose when they do not match",
)
def _(env: Env) -> Spec:
    src = (env.fx.smooth_run / "trajectory_kitti.txt").read_text().splitlines()
    est = env.file("est.txt", "\n".join(src[:5]) + "\n")
    return Spec(drift_args(env.fx, est), (str(est), str(gt_path(env.fx))))


@case("drift", "format_unknown", "type", "--format csv")
def _(env: Env) -> Spec:
    return Spec(drift_args(env.fx, gt_path(env.fx), "--format", "csv"), ("--format",))


@case("drift", "out_is_a_folder", "output", "--out names a folder")
def _(env: Env) -> Spec:
    d = env.path("folder")
    note = env.user_file(d)
    return Spec(drift_args(env.fx, gt_path(env.fx), "--out", str(d)), ("--out",), guards=(note,))


@case("drift", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(drift_args(env.fx, gt_path(env.fx), "--out", str(ro / "d.json")), (str(ro),))


# =========================================================================== calibrate
def calib_args(env: Env, *runs: Path, out: Path | None = None) -> list[str]:
    args = ["calibrate"]
    for r in runs:
        args += ["--run", str(r)]
    return [*args, "--out", str(out or env.path("calib.json"))]


@case("calibrate", "valid", "valid", "the single-mode smooth run", expect="ok", silent="")
def _(env: Env) -> Spec:
    out = env.path("calib.json")
    return Spec(calib_args(env, env.fx.smooth_run, out=out), check=json_finite(out, "cov_scale"))


@case("calibrate", "run_missing", "missing_file", "--run names no folder")
def _(env: Env) -> Spec:
    run = env.path("none")
    return Spec(calib_args(env, run), (str(run),))


@case("calibrate", "run_empty", "empty_file", "--run is an empty folder")
def _(env: Env) -> Spec:
    run = env.path("empty")
    run.mkdir()
    return Spec(calib_args(env, run), (str(run),))


@case("calibrate", "frames_garbage", "garbage_file", "frames.csv of garbage")
def _(env: Env) -> Spec:
    run = env.clone(env.fx.smooth_run, "run")
    path = env.replace(run / "frames.csv", GARBAGE)
    return Spec(calib_args(env, run), (str(path),))


@case("calibrate", "frames_binary", "binary_file", "a binary frames.csv")
def _(env: Env) -> Spec:
    run = env.clone(env.fx.smooth_run, "run")
    path = env.replace(run / "frames.csv", BINARY)
    return Spec(calib_args(env, run), (str(path),))


@case(
    "calibrate",
    "frames_truncated",
    "truncated_file",
    "frames.csv cut mid-row",
    silent="a scale fitted on a half-written table",
)
def _(env: Env) -> Spec:
    run = env.clone(env.fx.smooth_run, "run")
    path = env.replace(run / "frames.csv", truncated(env.fx.smooth_run / "frames.csv", 0.7))
    return Spec(calib_args(env, run), (str(path),))


@case(
    "calibrate",
    "killed_smooth_run",
    "partial_input",
    "a smooth folder without summary.json",
    silent="a scale fitted on a run that did not finish",
)
def _(env: Env) -> Spec:
    run = env.clone(env.fx.smooth_run, "run")
    (run / "summary.json").unlink()
    return Spec(calib_args(env, run), ("summary.json", str(run)))


@case(
    "calibrate",
    "negative_covariance",
    "range",
    "frames.csv with a negative fix variance",
    silent="a scale fitted on a covariance that is no covariance",
)
def _(env: Env) -> Spec:
    run = env.clone(env.fx.smooth_run, "run")
    lines = (env.fx.smooth_run / "frames.csv").read_text().splitlines()
    head = lines[0].split(",")
    k = head.index("fix_cov_ee")
    rows = []
    for ln in lines[1:]:
        cells = ln.split(",")
        cells[k] = "-" + cells[k].lstrip("-")
        rows.append(",".join(cells))
    path = env.replace(run / "frames.csv", "\n".join([lines[0], *rows]) + "\n")
    return Spec(calib_args(env, run), (str(path), "fix_cov"))


@case("calibrate", "out_is_a_folder", "output", "--out names a folder")
def _(env: Env) -> Spec:
    d = env.path("folder")
    note = env.user_file(d)
    return Spec(calib_args(env, env.fx.smooth_run, out=d), (str(d), "--out"), guards=(note,))


@case("calibrate", "out_read_only", "output", "--out inside a read-only folder")
def _(env: Env) -> Spec:
    ro = env.readonly()
    return Spec(calib_args(env, env.fx.smooth_run, out=ro / "c.json"), (str(ro),))


@case(
    "calibrate",
    "disk_full",
    "disk",
    "--out on a full disk",
    silent="an empty or half calibration file",
)
def _(env: Env) -> Spec:
    if not IS_ROOT:
        return Spec([], skip="mounting a tmpfs needs root")
    disk = env.full_disk()
    out = disk / "c.json"
    return Spec(
        calib_args(env, env.fx.smooth_run, out=out),
        (str(disk),),
        after=lambda: f"{out} written on a full disk" if out.exists() else None,
    )


# --------------------------------------------------------------------------- judging
@dataclass
class Result:
    """The verdict of one case."""

    name: str
    command: str
    kind: str
    what: str
    expect: str
    silent: str
    verdict: str
    as_expected: bool
    reason: str
    rc: int | None
    message: list[str]
    seconds: float
    note: str = ""


def judge(c: Case, spec: Spec, res: Outcome, lost: list[str], partial: str | None) -> tuple:
    """``(verdict, reason, message)`` of one run."""
    msg = error_lines(res) if res.rc != 0 else []
    text = " ".join(msg)
    if lost:
        return "data_loss", f"changed or removed: {', '.join(lost[:3])}", msg
    if partial:
        return "partial", partial, msg
    if res.memory_killed:
        return "crash", f"memory above {MEMORY_LIMIT_MB} MB", msg
    if res.timed_out:
        return "crash", f"still running after {res.seconds:.0f} s", msg
    if "Traceback (most recent call last)" in res.stderr:
        last = [x for x in res.stderr.strip().splitlines() if x.strip()][-1:]
        return "crash", f"traceback: {last[0][:200] if last else ''}", last
    if res.rc is None or res.rc < 0:
        return "crash", f"killed by signal {-(res.rc or 0)}", msg
    if res.rc != 0:
        named = [m for m in spec.mentions if m in text]
        if spec.mentions and not named:
            return "crash", f"the message names none of {list(spec.mentions)}", msg
        if len(msg) > 2:
            return "crash", f"a message of {len(msg)} lines", msg
        return "clear_error", f"exit {res.rc}", msg
    if c.expect == "clear_error":
        why = spec.check(res) if spec.check else "exit 0"
        return "silent", f"{why or 'exit 0'}: {c.silent}", msg
    why = spec.check(res) if spec.check else None
    if why:
        return "silent", why, msg
    return "ok", "exit 0", msg


def run_case(c: Case, fx: Fixtures, work: Path) -> Result:
    folder = work / c.name.replace("/", "__")
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    env = Env(fx, folder)
    t0 = time.monotonic()
    note = ""
    try:
        spec = c.build(env)
        if spec.skip:
            return Result(
                c.name,
                c.command,
                c.kind,
                c.what,
                c.expect,
                c.silent,
                "skipped",
                True,
                spec.skip,
                None,
                [],
                0.0,
            )
        before = snapshot(list(spec.guards))
        partial = None
        if spec.kill is not None:
            k = spec.kill
            first, killed = run_command(spec.args, folder, spec.timeout, k.when)
            if not killed:
                note = f"finished before the kill (exit {first.rc}): inconclusive"
            partial = k.state()
            res, _ = run_command(k.rerun, folder, spec.timeout)
        else:
            res, _ = run_command(spec.args, folder, spec.timeout)
        lost = changed(before, snapshot(list(spec.guards)))
        if partial is None and spec.after is not None:
            partial = spec.after()
        verdict, reason, msg = judge(c, spec, res, lost, partial)
    except Exception as err:
        return Result(
            c.name,
            c.command,
            c.kind,
            c.what,
            c.expect,
            c.silent,
            "error",
            False,
            f"the case itself failed: {err!r}",
            None,
            [],
            time.monotonic() - t0,
        )
    finally:
        for fn in reversed(env.cleanups):
            with contextlib.suppress(Exception):
                fn()
    return Result(
        c.name,
        c.command,
        c.kind,
        c.what,
        c.expect,
        c.silent,
        verdict,
        verdict == c.expect,
        reason,
        res.rc,
        msg,
        time.monotonic() - t0,
        note,
    )


# --------------------------------------------------------------------------- key sweep
SWEEP_VALUES = {"negative": -1, "zero": 0, "nan": ".nan", "inf": ".inf", "huge": "1e12"}
"""The values of the key sweep (YAML spelling of the override)."""

SWEEP_NEGATIVE_OK = {
    "train:seed", "init.seed", "evaluate:init-seed", "quality_coef", "cov_coef", "min_z_m",
}  # fmt: skip
"""Keys that take a negative value (seeds reduced modulo 2**32, coefficients)."""
SWEEP_ZERO_OK = {
    "seed",
    "confirm_first",
    "min_z_m",
    "contrast_weight",
    "contrast_min_sep_px",
    "init.seed",
    "init-seed",
    "margin",
    "min_depth_m",
    "crop_jitter_m",
    "val_crop_jitter_m",
    "init.lateral_m",
    "init.longitudinal_m",
    "init.yaw_deg",
    "init-lateral",
    "init-longitudinal",
    "init-yaw",
    "optim.weight_decay",
    "optim.grad_clip",
    "optim.betas",
    "num_workers",
    "val_every",
    "model.search_level",
    "model.search_weight",
    "min_quality",
    "model.quality_coef",
    "model.cov_coef",
    "model.pab_alpha",
    "model.beta_low",
    "search.peak_radius",
    "search.window_yaw_deg",
    "solver.fixed_lambda",
    "solver.stop_trans_m",
    "solver.stop_rot_rad",
    "kiss.min_range_m",
    "kiss.max_threads",
    "fix.gate_reset_after",
    "hypotheses.max_rounds",
    "hypotheses.relocalize_min_support",
    "fallback.min_inliers",
    "fallback.min_inlier_fraction",
    "isam_relinearize_threshold",
    "odom.sigma_xy_per_m",
    "odom.sigma_yaw_per_deg",
    "odom.sigma_yaw_per_m",
    "start",
    "fix_outlier_fraction",
    "checkpoint_every_frames",
    "anchor_every_frames",
    "anchor_warmup_frames",
    "anchor_relocalize_after",
    "rebatch_every_frames",
    "referee_keep_share",
    "frame_figures",
}
"""Keys where 0 means something (no jitter, no clipping, all cores, never, the first ...)."""
SWEEP_HUGE_BAD = {
    "image_size",
    "n_points",
    "sat_size_px",
    "crop_jitter_m",
    "val_crop_jitter_m",
    "init.yaw_deg",
    "init-yaw",
    "init.lateral_m",
    "init.longitudinal_m",
    "init-lateral",
    "init-longitudinal",
    "model.strides",
    "model.channels",
    "solver.iterations",
    "search.window_m",
    "search.window_yaw_deg",
    "search.upsample",
    "search.top_k",
    "search.refine_top_k",
    "model.search_level",
    "min_quality",
    "optim.betas",
    "batch_size",
    "val_batch_size",
    "num_workers",
    "kiss.max_threads",
    "fallback.min_inlier_fraction",
    "referee_keep_share",
    "anchor_relocalize_after",
    "anchor_warmup_frames",
    "anchor_agree_m",
    "anchor_agree_deg",
    "rebatch_every_frames",
    "rebatch_window_frames",
    "fix_outlier_fraction",
    "sat_zoom",
    "sat_scale",
    "sat_window_px",
    "sat_window_step_px",
    "synth:drives",
    "synth:frames",
    "synth:size",
    "synth:margin",
    "demo:frames",
    "size_m",
    "plot_dpi",
    "dpi",
    "min_depth_m",
    "kiss.min_range_m",
    "model.beta_low",
    "fix_frames",
    "contrast_points",
    "fix_search_min_m",
    "min_z_m",
    "confirm_first",
}
"""Keys where 1e12 must be refused: memory or time blow up, or it is out of the key's domain
(a probability, a zoom level, a yaw half-width over 180 deg, a prior offset over 1 km), or it
must stay below another key (``min_depth_m < max_depth_m``)."""


def sweep_allowed(command: str, key: str, kind: str) -> bool:
    """True when ``kind`` (negative, zero, nan, inf, huge) is a valid value of ``key``: nan and
    inf never; negative for :data:`SWEEP_NEGATIVE_OK`, zero for :data:`SWEEP_ZERO_OK`; huge
    unless in :data:`SWEEP_HUGE_BAD` (a key matches a set entry by its last dotted parts, or as
    ``command:key``)."""
    if kind in ("nan", "inf"):
        return False
    table = {"negative": SWEEP_NEGATIVE_OK, "zero": SWEEP_ZERO_OK, "huge": SWEEP_HUGE_BAD}[kind]
    parts = key.split(".")
    tails = {".".join(parts[k:]) for k in range(len(parts))} | {f"{command}:{key}"}
    hit = bool(tails & table)
    return not hit if kind == "huge" else hit


def _numeric_keys(cls: Any, prefix: str = "") -> Iterator[tuple[str, str]]:
    """``(dotted key, "int" | "float" | "tuple")`` of the numeric fields of a dataclass."""
    import typing

    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        union = typing.get_origin(tp) in (typing.Union, types.UnionType)
        base = args[0] if union and args else tp
        if dataclasses.is_dataclass(base):
            yield from _numeric_keys(base, f"{key}.")
        elif base in (int, float) and base is not bool:
            yield key, base.__name__
        elif typing.get_origin(base) in (tuple, list):
            inner = [a for a in typing.get_args(base) if a is not Ellipsis]
            if inner and all(a in (int, float) for a in inner):
                yield key, "tuple"


CONFIG_CLASSES = {
    "train": ("sibcl_fg.training.config:TrainConfig", "sibcl_fg.train:TrainConfig"),
    "evaluate": ("sibcl_fg.eval.single_frame:EvalConfig", "sibcl_fg.evaluate:EvalConfig"),
    "smooth": ("sibcl_fg.sequential:SmoothConfig", "sibcl_fg.pipeline:SmoothConfig"),
    "demo": ("sibcl_fg.demo:DemoConfig",),
    "model": ("sibcl_fg.models:ModelConfig",),
}
"""Where each command's config dataclass lives (the first that imports is used)."""


def config_class(what: str) -> Any:
    """The config dataclass of ``what`` (a key of :data:`CONFIG_CLASSES`)."""
    import importlib

    for spec in CONFIG_CLASSES[what]:
        module, _, name = spec.partition(":")
        try:
            return getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"no config class for {what}: tried {CONFIG_CLASSES[what]}")


def sweep_cases(fx: Fixtures) -> list[tuple[str, str, str, list[str]]]:
    """``(command, key, kind, argv)`` of every key and value of the sweep.

    Every command reads an empty dataset root: a value that passes the checks of the config
    and those a command makes before its work fails on the first file it reads there. The
    model keys (one ``ModelConfig`` for all commands) are swept under ``train``, the
    smooth keys of ``demo`` (the same ``SmoothConfig``) with -1 and nan only.
    """
    train_cls, eval_cls, smooth_cls, demo_cls = (
        config_class(w) for w in ("train", "evaluate", "smooth", "demo")
    )
    sweep = fx.root / "sweep"
    empty = nowhere = sweep / "empty_dataset"
    split = fx.world / "test1_files.txt"
    out: list[tuple[str, str, str, list[str]]] = []
    k = 0

    def value(kind: str, tp: str, key: str) -> str:
        v: Any = SWEEP_VALUES[kind]
        if tp == "int" and kind == "huge":
            v = 10**12
        if tp != "tuple":
            return str(v)
        three = ("quality_coef", "cov_coef", "offset_scale", "strides", "channels")
        n = 3 if key.endswith(three) else 2
        return "[" + ",".join([str(v)] * n) + "]"

    def argv(command: str, *extra: str) -> list[str]:
        nonlocal k
        k += 1
        run_out = str(sweep / f"out{k}")
        if command == "train":
            return ["train", "--config", str(sweep / "train.yaml"), "--out", run_out, *extra]
        if command == "evaluate":
            return [
                "evaluate",
                "--data",
                str(nowhere),
                "--split",
                str(split),
                "--checkpoint",
                str(fx.ckpt),
                "--out",
                run_out,
                "device=cpu",
                *extra,
            ]
        if command == "smooth":
            return [
                "smooth",
                "--data",
                str(empty),
                "--drive",
                fx.drive_test,
                "--checkpoint",
                str(fx.ckpt),
                "--out",
                run_out,
                *SMOOTH,
                *extra,
            ]
        if command == "demo":
            return [
                "demo",
                "--data",
                str(empty),
                "--drive",
                fx.drive_test,
                "--checkpoint",
                str(fx.ckpt),
                "--out",
                run_out,
                *DEMO,
                *extra,
            ]
        if command == "synth":
            return ["synth", "--out", str(sweep / "a_file"), *extra]
        return ["plot", "--run", str(nowhere), *extra]

    keys = {
        "train": list(_numeric_keys(train_cls)),
        "evaluate": [kt for kt in _numeric_keys(eval_cls) if not kt[0].startswith("model.")],
        "smooth": [kt for kt in _numeric_keys(smooth_cls) if not kt[0].startswith("model.")],
        "demo": [kt for kt in _numeric_keys(demo_cls) if not kt[0].startswith("smooth.")],
    }
    for command, items in keys.items():
        for key, tp in items:
            for kind in SWEEP_VALUES:
                if tp == "int" and kind in ("nan", "inf"):
                    continue  # an integer key: nan / inf are type errors
                out.append((command, key, kind, argv(command, f"{key}={value(kind, tp, key)}")))
    for key, tp in _numeric_keys(smooth_cls):
        for kind in ("negative",) if tp == "int" else ("negative", "nan"):
            ov = f"smooth.{key}={value(kind, tp, key)}"
            out.append(("demo", f"smooth.{key}", kind, argv("demo", ov)))
    opts = [
        ("synth", "--seed", "int"),
        ("synth", "--drives", "int"),
        ("synth", "--frames", "int"),
        ("synth", "--size", "float"),
        ("synth", "--margin", "float"),
        ("evaluate", "--init-lateral", "float"),
        ("evaluate", "--init-longitudinal", "float"),
        ("evaluate", "--init-yaw", "float"),
        ("evaluate", "--init-seed", "int"),
        ("plot", "--dpi", "float"),
        ("demo", "--frames", "int"),
    ]
    for command, opt, tp in opts:
        for kind, v in SWEEP_VALUES.items():
            if tp == "int" and kind in ("nan", "inf"):
                continue
            val = str(10**12) if tp == "int" and kind == "huge" else str(v).lstrip(".")
            out.append((command, opt.lstrip("-"), kind, argv(command, opt, val)))
    return out


def fork_server() -> None:
    """Read ``{"argv", "stdout", "stderr"}`` JSON lines; fork ``sibcl_fg.cli.main(argv)`` for
    each (the package imported once) and answer ``{"rc"}`` lines."""
    import sibcl_fg.cli as cli

    for what in CONFIG_CLASSES:  # the commands' modules, imported once before the forks
        config_class(what)
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    nowhere = "/nonexistent/fault_matrix"
    for warm in (
        ["train", "--config", nowhere, "--out", nowhere],
        ["synth", "--frames", "0"],
        ["evaluate", "--data", nowhere, "--split", nowhere, "x"],
        ["smooth", "--data", nowhere, "--drive", "d", "x"],
        ["demo", "--data", nowhere, "x"],
        ["plot", "--run", nowhere],
        ["drift", "--gt", nowhere, "--est", nowhere],
        ["calibrate", "--run", nowhere, "--out", nowhere],
    ):
        sink = io.StringIO()
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            with contextlib.suppress(BaseException):
                cli.main(warm)  # the imports inside the commands, once

    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid == 0:
            fd_out = os.open(req["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            fd_err = os.open(req["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
            os.dup2(fd_out, 1)
            os.dup2(fd_err, 2)
            sys.stdout = os.fdopen(1, "w", buffering=1)
            sys.stderr = os.fdopen(2, "w", buffering=1)
            code = 0
            try:
                cli.main(req["argv"])
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except BaseException:
                import traceback

                traceback.print_exc()
                code = 1
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        t0 = time.monotonic()
        rc = None
        while time.monotonic() - t0 < req.get("timeout", 120):
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                rc = os.waitstatus_to_exitcode(status)
                break
            time.sleep(0.02)
        if rc is None:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        print(json.dumps({"rc": rc, "seconds": time.monotonic() - t0}), flush=True)


def _serve(items: list[tuple[int, tuple[str, str, str, list[str]]]], folder: Path) -> list:
    """Run ``items`` through one fork server; ``[(index, record)]``."""
    server = subprocess.Popen(
        [sys.executable, __file__, "--fork-server"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=_env(),
        cwd=folder,
    )
    assert server.stdin is not None and server.stdout is not None
    done = []
    try:
        for i, (command, key, kind, argv) in items:
            o, e = folder / f"{i}.out", folder / f"{i}.err"
            req = {"argv": argv, "stdout": str(o), "stderr": str(e)}
            server.stdin.write(json.dumps(req) + "\n")
            server.stdin.flush()
            ready, _, _ = select.select([server.stdout], [], [], 300)
            if not ready:
                raise RuntimeError("the fork server does not answer")
            reply = json.loads(server.stdout.readline())
            res = Outcome(
                reply["rc"],
                o.read_text(errors="replace"),
                e.read_text(errors="replace"),
                reply["seconds"],
            )
            done.append((i, _sweep_record(command, key, kind, res)))
    finally:
        server.stdin.close()
        server.wait()
    return done


def run_sweep(fx: Fixtures, say: Callable[[str], None], only: str | None, jobs: int) -> list:
    """Run the key sweep through ``jobs`` fork servers; one record per key and value."""
    folder = fx.root / "sweep"
    shutil.rmtree(folder, ignore_errors=True)
    (folder / "empty_dataset").mkdir(parents=True)
    (folder / "a_file").write_text("in the way of synth --out\n")
    (folder / "train.yaml").write_text(yaml.safe_dump(_train_dict(folder / "empty_dataset")))
    items = list(enumerate(sweep_cases(fx)))
    if only:
        items = [x for x in items if _match(f"sweep/{x[1][0]}/{x[1][1]}={x[1][2]}", only)]
    t0 = time.monotonic()
    parts = [items[j :: max(jobs, 1)] for j in range(max(jobs, 1))]
    with ThreadPoolExecutor(len(parts)) as pool:
        done = [r for f in [pool.submit(_serve, p, folder) for p in parts] for r in f.result()]
    records = [r for _, r in sorted(done, key=lambda x: x[0])]
    say(f"key sweep: {len(records)} values in {time.monotonic() - t0:.0f} s")
    return records


STAND_INS = ("empty_dataset", "a_file")
"""The inputs the sweep's commands fail on once a value passed the checks."""


def _sweep_record(command: str, key: str, kind: str, res: Outcome) -> dict:
    """Classify one sweep value: refused naming the key, accepted, or a crash."""
    msg = error_lines(res) if res.rc != 0 else []
    text = " ".join(msg)
    short = key.rsplit(".", 1)[-1]
    if "Traceback (most recent call last)" in res.stderr:
        last = [x for x in res.stderr.strip().splitlines() if x.strip()][-1:]
        verdict, reason = "crash", last[0][:200] if last else "traceback"
    elif res.rc is None:
        verdict, reason = "crash", "hung"
    elif res.rc != 0 and any(x in text for x in STAND_INS):
        verdict, reason = "accepted", text[:200]  # failed later, on the stand-in input
    elif res.rc != 0 and (short in text or key in text):
        verdict, reason = "clear_error", text[:200]
    elif res.rc != 0:
        verdict, reason = "crash", f"a message naming neither the key nor the input: {text[:160]}"
    else:
        verdict, reason = "accepted", "exit 0"
    allowed = sweep_allowed(command, key, kind)
    good = verdict == ("accepted" if allowed else "clear_error")
    return {
        "command": command,
        "key": key,
        "kind": kind,
        "verdict": verdict,
        "expect": "accepted" if allowed else "clear_error",
        "as_expected": good,
        "rc": res.rc,
        "seconds": round(res.seconds, 2),
        "reason": reason,
    }


# --------------------------------------------------------------------------- main
def _match(name: str, pattern: str) -> bool:
    return any(fnmatch.fnmatch(name, p) or p in name for p in pattern.split(","))


def print_table(results: list[Result], sweep: list[dict]) -> None:
    """The verdict table (rich) and the counts."""
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(Console().width, 200))
    t = Table(title="sibcl-fg fault matrix")
    for col in ("case", "expect", "verdict", "", "rc", "s", "reason / message"):
        t.add_column(col, overflow="fold")
    for r in results:
        flag = "" if r.as_expected else "!!"
        detail = r.reason if r.verdict not in ("clear_error",) else " ".join(r.message)[:160]
        if r.note:
            detail += f" ({r.note})"
        t.add_row(r.name, r.expect, r.verdict, flag, str(r.rc), f"{r.seconds:.0f}", detail)
    console.print(t)
    counts = Counter(r.verdict for r in results)
    console.print(
        "verdicts: " + ", ".join(f"{v} {counts.get(v, 0)}" for v in (*VERDICTS, "skipped", "error"))
    )
    if sweep:
        bad = [s for s in sweep if not s["as_expected"]]
        st = Table(title=f"key sweep: {len(sweep)} values, {len(bad)} not as expected")
        for col in ("command", "key", "value", "expect", "verdict", "reason"):
            st.add_column(col, overflow="fold")
        for s in bad:
            st.add_row(
                s["command"], s["key"], s["kind"], s["expect"], s["verdict"], s["reason"][:120]
            )
        console.print(st)


def summarize(results: list[Result], sweep: list[dict]) -> dict[str, Any]:
    by_cmd: dict[str, Counter] = defaultdict(Counter)
    for r in results:
        by_cmd[r.command][r.verdict] += 1
    sweep_counts: dict[str, Any] = {}
    if sweep:
        sweep_counts = {
            "values": len(sweep),
            "verdicts": dict(Counter(s["verdict"] for s in sweep)),
            "not_as_expected": sum(not s["as_expected"] for s in sweep),
            "by_command": {
                c: dict(Counter(s["verdict"] for s in sweep if s["command"] == c))
                for c in sorted({s["command"] for s in sweep})
            },
        }
    return {
        "cases": len(results),
        "verdicts": {
            v: sum(r.verdict == v for r in results) for v in (*VERDICTS, "skipped", "error")
        },
        "not_as_expected": sum(not r.as_expected for r in results if r.verdict != "skipped"),
        "by_command": {c: dict(by_cmd[c]) for c in COMMANDS if c in by_cmd},
        "sweep": sweep_counts,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", type=Path, help="write the results as JSON here")
    p.add_argument("--only", help="run the cases matching these glob patterns / substrings (,)")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--workdir", type=Path, help="keep the fixtures and case folders here")
    p.add_argument("--jobs", type=int, default=3, help="cases run at the same time")
    p.add_argument("--no-sweep", action="store_true", help="skip the key sweep")
    p.add_argument("--fork-server", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.fork_server:
        fork_server()
        return 0
    cases = [c for c in CASES if not a.only or _match(c.name, a.only)]
    if a.list:
        for c in cases:
            print(f"{c.name:48s} {c.kind:14s} expect {c.expect:12s} {c.what}")
        print(
            f"{len(cases)} cases over {len({c.command for c in cases})} commands (+ the key sweep)"
        )
        return 0

    def say(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    def stop(signum: int, frame: Any) -> None:
        for pgid in list(_RUNNING):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGKILL)
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    t0 = time.monotonic()
    tmp = None
    if a.workdir is None:
        tmp = tempfile.mkdtemp(prefix="fault_matrix.")
        a.workdir = Path(tmp)
    root = a.workdir.resolve()
    try:
        fx = build_fixtures(root / "fixtures", say)
        shared = snapshot([fx.world, fx.ckpt.parent, fx.smooth_run, fx.eval_run])
        say(f"{len(cases)} cases, {a.jobs} at a time")
        results: list[Result] = []
        pool = ThreadPoolExecutor(max(a.jobs, 1))
        try:
            futs = {
                pool.submit(run_case, c, fx, root / "cases"): c
                for c in sorted(cases, key=lambda c: -c.cost)
            }
            for fut in as_completed(futs):
                r = fut.result()
                results.append(r)
                mark = "" if r.as_expected else "  <-- " + r.reason[:150]
                say(f"{len(results):3d}/{len(cases)} {r.name}: {r.verdict}{mark}")
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
        order = {c.name: i for i, c in enumerate(CASES)}
        results.sort(key=lambda r: order[r.name])
        lost = changed(shared, snapshot([fx.world, fx.ckpt.parent, fx.smooth_run, fx.eval_run]))
        if lost:
            say(f"the shared fixtures changed: {lost[:5]}")
        sweep = [] if a.no_sweep else run_sweep(fx, say, a.only, a.jobs)
        print_table(results, sweep)
        summary = summarize(results, sweep)
        summary["wall_s"] = time.monotonic() - t0
        summary["fixtures_unchanged"] = not lost
        summary["root"] = IS_ROOT
        print(json.dumps({k: summary[k] for k in ("verdicts", "by_command", "wall_s")}))
        if a.out:
            doc = {
                "summary": summary,
                "cases": [dataclasses.asdict(r) for r in results],
                "sweep": sweep,
            }
            a.out.write_text(json.dumps(doc, indent=2) + "\n")
            say(f"wrote {a.out}")
    finally:
        for pgid in list(_RUNNING):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(pgid, signal.SIGKILL)
        for m in list(_MOUNTS):
            _umount(m)
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
