"""A split list that is not text (a binary file given as --split) is a clear error naming the
file, not a UnicodeDecodeError traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from sibcl_fg.data.kitti import read_split_file
from sibcl_fg.errors import DataError


def test_a_binary_split_list_is_a_clear_error(tmp_path: Path) -> None:
    split = tmp_path / "split.txt"
    split.write_bytes(bytes(range(128, 256)))
    with pytest.raises(DataError, match=rf"^{split}: not a text file \(a split list expected\)$"):
        read_split_file(split)
