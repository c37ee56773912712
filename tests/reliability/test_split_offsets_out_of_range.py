"""Split offsets outside [-1, 1] are refused naming the split file and line (they scale to
priors of +-20 m / +-10 deg; a 5 would put the prior 100 m away and still be reported as a
test result), and a split list that is not text is a clear error."""

from __future__ import annotations

from pathlib import Path

import pytest

from sibcl_fg.data.kitti import read_split_file
from sibcl_fg.errors import DataError

KEY = "2030_01_18/2030_01_18_drive_0002_sync/0000000000.png"


@pytest.mark.parametrize("offsets", ["5 0.2 -0.3", "0.1 -1.5 0", "0 0 1.0001", "-1.01 0 0"])
def test_offsets_outside_the_unit_box_are_refused(tmp_path: Path, offsets: str) -> None:
    split = tmp_path / "test1_files.txt"
    split.write_text(f"{KEY} 0.1 0.2 0.3\n# a comment\n{KEY} {offsets}\n")
    with pytest.raises(DataError) as err:
        read_split_file(split)
    msg = str(err.value)
    assert msg.startswith(f"{split}:3: offsets must lie in [-1, 1]") and offsets in msg


def test_offsets_on_the_bounds_are_kept(tmp_path: Path) -> None:
    split = tmp_path / "test1_files.txt"
    split.write_text(f"{KEY} -1 1 0\n{KEY}\n")
    frames = read_split_file(split)
    assert [f.offsets for f in frames] == [(-1.0, 1.0, 0.0), None]
