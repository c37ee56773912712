"""Result tables and self-contained HTML reports.

:func:`write_report` writes ONE HTML file that needs nothing else: images are embedded as
base64 ``data:`` URIs, the CSS is inline, there are no scripts and no external references, so
the file can be mailed, archived or opened offline. All text is HTML-escaped.
:func:`table_markdown` renders the same tables for the README and the console;
:func:`print_table` prints one as a rich table, the package's one console table printer.

A section is a dict with ``"heading"`` (str, required) and optionally ``"text"`` (plain text;
blank lines separate paragraphs), ``"table"`` (``{"columns": [...], "rows": [[...], ...]}``)
and ``"images"`` (paths of PNG / JPEG / GIF / SVG files).
"""

from __future__ import annotations

import base64
import html
import logging
import math
import numbers
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sibcl_fg import __version__
from sibcl_fg.io import atomic_write_text

log = logging.getLogger(__name__)

_SECTION_KEYS = frozenset({"heading", "text", "table", "images"})
_MIME = {
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".gif": "image/gif",
    ".svg": "image/svg+xml",
}
_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 72em; padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #444; padding-bottom: .2em; }
h2 { margin-top: 1.8em; border-bottom: 1px solid #bbb; }
table { border-collapse: collapse; margin: 1em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .3em .6em; }
th { background: #f0f0f0; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr:nth-child(even) td { background: #fafafa; }
figure { margin: 1em 0; }
img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: .85em; color: #666; }
footer { margin-top: 3em; font-size: .8em; color: #888; }
""".strip()


# --------------------------------------------------------------------------- cells
def _is_number(x: Any) -> bool:
    return isinstance(x, numbers.Real | np.number) and not isinstance(x, bool | np.bool_)


def format_cell(value: Any) -> str:
    """A table cell as text: None / NaN -> ``n/a``, integers as they are, floats with 3
    decimals (1 from 100, scientific below 0.001 or from 100 000), anything else ``str``."""
    if value is None:
        return "n/a"
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        x = float(value)
        if math.isnan(x):
            return "n/a"
        if math.isinf(x):
            return "inf" if x > 0 else "-inf"
        if x == 0:
            return "0"
        ax = abs(x)
        if ax >= 1e5 or ax < 1e-3:
            return f"{x:.3e}"
        return f"{x:.1f}" if ax >= 100 else f"{x:.3f}"
    return str(value)


def _check_table(table: Mapping[str, Any]) -> tuple[list[Any], list[list[Any]]]:
    columns = list(table.get("columns", []))
    rows = [list(r) for r in table.get("rows", [])]
    for i, row in enumerate(rows):
        if len(row) != len(columns):
            raise ValueError(f"table row {i} has {len(row)} cells for {len(columns)} columns")
    return columns, rows


def _numeric_columns(columns: Sequence[Any], rows: Sequence[Sequence[Any]]) -> list[bool]:
    """Columns whose non-empty cells are all numbers (right-aligned)."""
    out = []
    for j in range(len(columns)):
        cells = [r[j] for r in rows if r[j] is not None]
        out.append(bool(cells) and all(_is_number(c) for c in cells))
    return out


def table_markdown(columns: Sequence[Any], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table (header, separator, rows; numeric columns right-aligned), cells
    formatted by :func:`format_cell`, ``|`` escaped."""
    columns, rows = _check_table({"columns": columns, "rows": rows})

    def cell(v: Any) -> str:
        text = v if isinstance(v, str) else format_cell(v)
        return text.replace("|", "\\|").replace("\n", " ")

    numeric = _numeric_columns(columns, rows)
    lines = [
        "| " + " | ".join(cell(str(c)) for c in columns) + " |",
        "|" + "|".join("---:" if n else "---" for n in numeric) + "|",
    ]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def print_table(
    title: str,
    header: Sequence[str],
    rows: Sequence[Sequence[Any]],
    caption: str | None = None,
    *,
    console: Any = None,
    min_width: int | None = None,
) -> Any:
    """Print a table with rich and return the rich ``Table``: the first column (the row's
    name) left-aligned and never wrapped, the others right-aligned; cells that are not
    strings are formatted by :func:`format_cell`. Without ``console``, a console that is not
    a terminal (a log file, a pipe) is at least ``min_width`` characters wide (default 10 per
    column + 20), so that wide tables are not squeezed."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, caption=caption or None, caption_justify="left")
    for i, label in enumerate(header):
        table.add_column(str(label), justify="left" if i == 0 else "right", no_wrap=i == 0)
    for row in rows:
        table.add_row(*(v if isinstance(v, str) else format_cell(v) for v in row))
    if console is None:
        console = Console()
        if not console.is_terminal:
            width = 10 * len(header) + 20 if min_width is None else min_width
            console = Console(width=max(console.width, width))
    console.print(table)
    return table


# --------------------------------------------------------------------------- HTML
def _esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _text_html(text: str) -> str:
    paragraphs = [p.strip() for p in str(text).replace("\r\n", "\n").split("\n\n")]
    return "\n".join(
        "<p>" + "<br>\n".join(_esc(line) for line in p.split("\n")) + "</p>"
        for p in paragraphs
        if p
    )


def _table_html(table: Mapping[str, Any]) -> str:
    columns, rows = _check_table(table)
    numeric = _numeric_columns(columns, rows)
    head = "".join(f"<th>{_esc(c)}</th>" for c in columns)
    body = []
    for row in rows:
        cells = "".join(
            f'<td class="num">{_esc(format_cell(v))}</td>'
            if num
            else f"<td>{_esc(format_cell(v))}</td>"
            for v, num in zip(row, numeric, strict=True)
        )
        body.append(f"<tr>{cells}</tr>")
    return (
        f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n"
        + "\n".join(body)
        + "\n</tbody>\n</table>"
    )


def _image_html(path: str | Path) -> str:
    path = Path(path)
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ValueError(f"{path}: unsupported image type (png, jpg, gif or svg)")
    if not path.is_file():
        raise FileNotFoundError(f"report image not found: {path}")
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    name = _esc(path.name)
    return (
        f'<figure><img src="data:{mime};base64,{data}" alt="{name}">'
        f"<figcaption>{name}</figcaption></figure>"
    )


def render_report(title: str, sections: Sequence[Mapping[str, Any]]) -> str:
    """The HTML text of :func:`write_report`."""
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en">',
        "<head>",
        '<meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{_esc(title)}</title>",
        f"<style>\n{_CSS}\n</style>",
        "</head>",
        "<body>",
        f"<h1>{_esc(title)}</h1>",
    ]
    for i, section in enumerate(sections):
        unknown = set(section) - _SECTION_KEYS
        if unknown:
            raise ValueError(
                f"section {i}: unknown keys {sorted(unknown)} (allowed: {sorted(_SECTION_KEYS)})"
            )
        if "heading" not in section:
            raise ValueError(f"section {i}: no 'heading'")
        parts.append("<section>")
        parts.append(f"<h2>{_esc(section['heading'])}</h2>")
        if section.get("text"):
            parts.append(_text_html(section["text"]))
        if section.get("table") is not None:
            parts.append(_table_html(section["table"]))
        for image in section.get("images") or ():
            parts.append(_image_html(image))
        parts.append("</section>")
    parts += [f"<footer>sibcl_fg {_esc(__version__)}</footer>", "</body>", "</html>", ""]
    return "\n".join(parts)


def write_report(out_path: str | Path, title: str, sections: Sequence[Mapping[str, Any]]) -> Path:
    """Write the sections as one self-contained HTML file (atomically); returns its path.

    Raises ValueError for a malformed section and FileNotFoundError for a missing image.
    """
    text = render_report(title, sections)
    path = atomic_write_text(out_path, text)
    log.info("wrote report %s (%d sections, %.0f kB)", path, len(sections), len(text) / 1e3)
    return path


__all__ = ["format_cell", "print_table", "render_report", "table_markdown", "write_report"]
