"""Result text generated from a study's plan: ``qbins docs --write`` / ``--check``.

A Markdown page holds blocks

    <!-- qbins:verdict DIR [COMPARISON] [brief] -->
    ...what `qbins verdict DIR` prints (one comparison's table, or one line with ``brief``)...
    <!-- /qbins:verdict -->

DIR is relative to the page's folder. ``--write`` replaces each block's body with the engine's
output now; ``--check`` names the first block that differs (a hand edit, or runs that landed since).
"""

from __future__ import annotations

import re
from pathlib import Path

from qbins.analysis.verdict import _p_text, _seeds_text, part_markdown, verdict, verdict_markdown
from qbins.errors import QbinsError

# a marker quoted in inline code (`<!-- qbins:verdict DIR -->`) is text, not a block
BLOCK = re.compile(r"((?<!`)<!-- qbins:verdict (?P<args>[^>]*?) -->\n)(?P<body>.*?)(<!-- /qbins:verdict -->)", re.S)
OPEN = re.compile(r"(?<!`)<!-- qbins:verdict ")


def brief_line(r: dict) -> str:
    """One comparison in one sentence: each task's word with its means and p, and the pooled word."""
    parts = []
    for t in r["tasks"]:
        if t["outcome"] is None:
            parts.append(f"{t['task']} ({_seeds_text(t['seeds'])}) not yet")
            continue
        parts.append(
            f"{t['task']} ({_seeds_text(t['seeds'])}) {t['word']}: {t['x']['mean']:,.0f} against "
            f"{t['y']['mean']:,.0f}, {_p_text(t.get('p'))}"
        )
    text = f"`{r['x_label']}` against `{r['y_label']}`: " + "; ".join(parts)
    p = r["pooled"]
    if p and p["outcome"] is not None:
        text += f"; pooled P = {p['p']:.2f} (95% CI {p['ci'][0]:.2f}-{p['ci'][1]:.2f}), {p['word']}"
    elif p:
        text += "; pooled: not yet"
    return text + "."


def render_block(page: Path, args: str, cache: dict) -> str:
    """The body of one block, ``args`` = "DIR [COMPARISON] [brief]" from the page ``page``."""
    words = args.split()
    if not words or len(words) > 3 or (len(words) == 3 and words[2] != "brief"):
        raise QbinsError(f"{page}: block '<!-- qbins:verdict {args} -->' is invalid: write DIR [COMPARISON] [brief]")
    study = (page.parent / words[0]).resolve()
    if study not in cache:
        cache[study] = verdict(study)
    result = cache[study]
    if len(words) == 1:
        return verdict_markdown(result)
    if len(words) == 3:
        picked = [c for c in result["comparisons"] if c["id"] == words[1]]
        if not picked:
            known = ", ".join(c["id"] for c in result["comparisons"])
            raise QbinsError(f"{page}: no comparison {words[1]!r} in {words[0]}: its plan has {known}")
        return brief_line(picked[0]) + "\n"
    try:
        return "\n".join(part_markdown(result, words[1])) + "\n"
    except QbinsError as e:
        raise QbinsError(f"{page}: {e}") from None


def blocks(page: Path) -> list[re.Match]:
    text = page.read_text()
    found = list(BLOCK.finditer(text))
    if len(OPEN.findall(text)) != len(found):
        raise QbinsError(f"{page}: a '<!-- qbins:verdict ... -->' block has no '<!-- /qbins:verdict -->' after it")
    return found


def update(pages: list[Path], write: bool) -> list[str]:
    """The blocks that differ from the engine's output, as "PAGE:LINE (DIR ...)"; ``write`` replaces them."""
    cache: dict = {}
    differ = []
    for page in pages:
        text = page.read_text()
        out, last = [], 0
        for m in blocks(page):
            body = render_block(page, m.group("args"), cache)
            if body != m.group("body"):
                line = text.count("\n", 0, m.start()) + 1
                differ.append(f"{page}:{line} ({m.group('args')})")
            out += [text[last : m.start("body")], body]
            last = m.end("body")
        new = "".join(out) + text[last:]
        if write and new != text:
            from qbins import io

            io.write_text(page, new)
    return differ


def default_pages(root: Path) -> list[Path]:
    """README.md and every Markdown page under docs/ that holds a block."""
    pages = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    return [p for p in pages if p.is_file() and OPEN.search(p.read_text())]
