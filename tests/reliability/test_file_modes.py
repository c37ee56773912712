"""Written files honour the umask (not tempfile's 0600), leave no temporary file, clean the
temporary files of killed saves, and name the file when the disk is full."""

from __future__ import annotations

import errno
import os
import stat
import subprocess
from pathlib import Path

import pytest
import torch

from sibcl_fg.checkpoint import load_checkpoint, save_checkpoint
from sibcl_fg.config import save_config
from sibcl_fg.io import (
    atomic_write_bytes,
    atomic_write_file,
    atomic_write_text,
    clean_stale_temps,
)


@pytest.fixture(params=[0o022, 0o027, 0o002])
def umask(request: pytest.FixtureRequest):
    old = os.umask(request.param)
    try:
        yield request.param
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_written_files_get_the_umask_mode(umask: int, tmp_path: Path) -> None:
    want = 0o666 & ~umask
    paths = [
        atomic_write_text(tmp_path / "a.json", "{}\n"),
        atomic_write_bytes(tmp_path / "sub" / "b.bin", b"\x00\x01"),
        save_config({"x": 1}, tmp_path),
        save_checkpoint(tmp_path / "last.pt", {"w": torch.zeros(2)}, {"encoder": "light"}),
    ]
    for path in paths:
        assert _mode(path) == want, f"{path}: {oct(_mode(path))} != {oct(want)}"
    # rewriting a file made 0600 by an earlier version gives it the umask's mode too
    os.chmod(paths[0], 0o600)
    assert _mode(atomic_write_text(paths[0], "[]\n")) == want
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "config.yaml", "last.pt", "sub"]
    assert load_checkpoint(tmp_path / "last.pt")["model"]["w"].shape == (2,)


def test_next_save_removes_temporaries_of_killed_saves(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    stale = [tmp_path / f".last.pt.{_dead_pid()}.k3j2h1.tmp", tmp_path / ".last.pt.a8x2_q0z.tmp"]
    live = tmp_path / f".last.pt.{os.getppid()}.zz9.tmp"  # a running writer's: kept
    other = tmp_path / f".best.pt.{_dead_pid()}.k3j2h1.tmp"  # another file's: kept
    for p in (*stale, live, other):
        p.write_bytes(b"half a checkpoint")
    save_checkpoint(path, {"w": torch.ones(1)}, {})
    assert not any(p.exists() for p in stale)
    assert live.exists() and other.exists() and path.is_file()
    assert clean_stale_temps(tmp_path / "best.pt") == [other]


def test_full_disk_names_the_file_and_keeps_the_old_one(tmp_path: Path) -> None:
    path = atomic_write_text(tmp_path / "summary.json", "old\n")

    def full(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(b"par")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OSError, match="No space left on device") as err:
        atomic_write_file(path, full)
    assert err.value.errno == errno.ENOSPC and str(path) in str(err.value)
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]
