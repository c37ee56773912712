"""The HTML report is self-contained and escaped; Markdown tables are well formed."""

from __future__ import annotations

import base64
import re

import numpy as np
import pytest

from sibcl_fg.eval.report import format_cell, table_markdown, write_report

# a 1x1 PNG
PNG_1PX = base64.b64decode(
    "iVBORw0KGgoAAAANSUhEUgAAAAEAAAABCAYAAAAfFcSJAAAADUlEQVR4nGP4z8DwHwAFAAH/iZk9HQAAAABJRU5ErkJggg=="
)


def test_report_embeds_images_and_escapes(tmp_path):
    img = tmp_path / "fig.png"
    img.write_bytes(PNG_1PX)
    path = write_report(
        tmp_path / "out" / "report.html",
        "Run <1> & co",
        [
            {"heading": "Summary <b>", "text": "first para & more\nline 2\n\n<script>x</script>"},
            {
                "heading": "Table",
                "table": {
                    "columns": ["method", "ATE m", "n"],
                    "rows": [["a<b", 0.123456, np.int64(5)], ["c", None, 7]],
                },
                "images": [img],
            },
        ],
    )
    html = path.read_text()
    assert html.startswith("<!DOCTYPE html>")
    assert "data:image/png;base64," + base64.b64encode(PNG_1PX).decode() in html
    assert 'src="/' not in html and "http" not in html and "<link" not in html
    assert "<script>" not in html and "&lt;script&gt;" in html
    assert "Run &lt;1&gt; &amp; co" in html and "a&lt;b" in html
    assert "<p>first para &amp; more<br>" in html
    assert '<td class="num">0.123</td>' in html and "n/a" in html
    assert len(re.findall(r"<section>", html)) == 2


def test_report_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.png"):
        write_report(
            tmp_path / "r.html", "t", [{"heading": "h", "images": [tmp_path / "missing.png"]}]
        )
    with pytest.raises(ValueError, match="unknown keys"):
        write_report(tmp_path / "r.html", "t", [{"heading": "h", "txt": "typo"}])
    with pytest.raises(ValueError, match="cells"):
        write_report(
            tmp_path / "r.html",
            "t",
            [{"heading": "h", "table": {"columns": ["a"], "rows": [[1, 2]]}}],
        )
    assert not (tmp_path / "r.html").exists()


def test_format_cell():
    assert format_cell(None) == "n/a"
    assert format_cell(float("nan")) == "n/a"
    assert format_cell(3) == "3"
    assert format_cell(np.float32(0.5)) == "0.500"
    assert format_cell(123.456) == "123.5"
    assert format_cell(1e-5) == "1.000e-05"
    assert format_cell(True) == "yes"
    assert format_cell("x") == "x"


def test_table_markdown():
    text = table_markdown(["estimate", "ATE m"], [["odo|metry", 1.5], ["fused", None]])
    lines = text.splitlines()
    assert lines[0] == "| estimate | ATE m |"
    assert lines[1] == "|---|---:|"
    assert lines[2] == "| odo\\|metry | 1.500 |"
    assert lines[3] == "| fused | n/a |"
