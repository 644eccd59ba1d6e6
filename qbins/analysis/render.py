"""The report's document model: a list of blocks (headings, paragraphs, tables, figures) rendered to
Markdown and to a self-contained HTML page (figures embedded)."""

from __future__ import annotations

import base64
import html
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd


@dataclass
class Block:
    kind: str  # h1, h2, h3, p, table, figure
    content: Any
    caption: str = ""


def _fmt(v: Any) -> str:
    if isinstance(v, float | np.floating):
        if not np.isfinite(v):
            return "n/a"
        return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e5 else f"{v:,.2f}".rstrip("0").rstrip(".")
    return str(v)


def _cell(v: Any) -> str:
    """A Markdown table cell: a '|' in the text (e.g. "max |loss|") would end the cell, so it is escaped."""
    return _fmt(v).replace("|", "\\|").replace("\n", " ")


def ci_text(lo: float, hi: float) -> str:
    """A 95% CI in return units, or "-" where there are too few seeds for one."""
    return f"[{lo:,.0f}, {hi:,.0f}]" if np.isfinite(lo) else "-"


def figure_link(figure: str | Path, markdown: str | Path | None) -> str:
    """How a Markdown page written to ``markdown`` links the image ``figure``: relative to the page's
    folder (so it resolves wherever the page is read); by the file name alone when there is no page."""
    if markdown is None:
        return Path(figure).name
    return Path(os.path.relpath(Path(figure).resolve(), Path(markdown).resolve().parent)).as_posix()


def to_markdown(blocks: list[Block], base: Path) -> str:
    lines = []
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            lines += ["#" * int(b.kind[1]) + " " + b.content, ""]
        elif b.kind == "p":
            lines += [b.content, ""]
        elif b.kind == "table":
            df: pd.DataFrame = b.content
            lines.append("| " + " | ".join(_cell(c) for c in df.columns) + " |")
            lines.append("|" + "---|" * len(df.columns))
            lines += ["| " + " | ".join(_cell(v) for v in row) + " |" for row in df.itertuples(index=False)]
            lines += ["", f"*{b.caption}*" if b.caption else "", ""]
        elif b.kind == "figure":
            lines += [f"![{b.caption}]({Path(b.content).relative_to(base).as_posix()})", ""]
    return "\n".join(lines)


def to_html(blocks: list[Block], title: str) -> str:
    css = (
        "body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}"
        "table{border-collapse:collapse;margin:1em 0;font-size:0.85em}td,th{border:1px solid #ccc;"
        "padding:3px 7px;text-align:left}th{background:#f3f3f3}td.num{text-align:right}"
        "img{max-width:100%;border:1px solid #eee}figcaption{color:#555;font-size:0.9em}"
        ".reproduced{color:#1a7f37;font-weight:600}.not-reproduced{color:#b42318;font-weight:600}"
    )
    out = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
        f"<style>{css}</style></head><body>"
    ]
    for b in blocks:
        if b.kind in ("h1", "h2", "h3"):
            out.append(f"<{b.kind}>{html.escape(b.content)}</{b.kind}>")
        elif b.kind == "p":
            out.append(f"<p>{html.escape(b.content)}</p>")
        elif b.kind == "table":
            df = b.content
            head = "".join(f"<th>{html.escape(str(c))}</th>" for c in df.columns)
            rows = []
            for row in df.itertuples(index=False):
                cells = []
                for col, v in zip(df.columns, row, strict=True):
                    cls = " class='num'" if isinstance(v, int | float | np.number) else ""
                    if col == "verdict" and v in ("reproduced", "not reproduced"):
                        cls = f" class='{v.replace(' ', '-')}'"
                    cells.append(f"<td{cls}>{html.escape(_fmt(v))}</td>")
                rows.append("<tr>" + "".join(cells) + "</tr>")
            cap = f"<caption>{html.escape(b.caption)}</caption>" if b.caption else ""
            out.append(f"<table>{cap}<tr>{head}</tr>{''.join(rows)}</table>")
        elif b.kind == "figure":
            data = base64.b64encode(Path(b.content).read_bytes()).decode()
            out.append(
                f"<figure><img alt='{html.escape(b.caption)}' src='data:image/png;base64,{data}'>"
                f"<figcaption>{html.escape(b.caption)}</figcaption></figure>"
            )
    out.append("</body></html>")
    return "\n".join(out)
