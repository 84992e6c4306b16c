"""The pieces of demewalk's self-contained HTML pages (report.py, compare.py): style, tables, image check.

Each page references only files written beside it. The image check is a small inline script that
writes into <pre id="check"> how many of the page's images loaded, so a headless browser (and a
test) can tell that nothing on it is broken.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from typing import Final

IMAGE_CHECK: Final = """<pre id="check">images: not checked (scripts are off)</pre>
<script>
window.addEventListener("load", () => {
  const imgs = Array.from(document.images);
  const ok = imgs.filter((im) => im.complete && im.naturalWidth > 0).length;
  document.getElementById("check").textContent =
    `images: ${ok} loaded, ${imgs.length - ok} broken, ${imgs.length} in all`;
});
</script>"""

STYLE: Final = """<style>
body { font-family: sans-serif; margin: 1.5em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: right; }
th { background: #f0f0f0; } td.l, th.l { text-align: left; }
img { max-width: 100%; border: 1px solid #ddd; }
.warn { color: #a00; }
.muted { color: #777; }
pre { background: #f7f7f7; padding: 0.5em; overflow-x: auto; font-size: 0.8em; }
</style>"""


def esc(x: object) -> str:
    """x as HTML text."""
    return html.escape(str(x))


def table(header: Sequence[str], rows: Sequence[Sequence[object]], left: int = 0, markup: int = 0) -> str:
    """An HTML table: the first `left` columns left-aligned; the first `markup` cells of each body row
    are HTML already (links), every other cell is escaped."""
    def cell(tag: str, i: int, v: object, is_markup: bool) -> str:
        return f"<{tag}{' class=l' if i < left else ''}>{v if is_markup else esc(v)}</{tag}>"

    head = "".join(cell("th", i, h, False) for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(cell("td", i, v, i < markup) for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
