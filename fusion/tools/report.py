"""Self-contained HTML reports: headings, paragraphs, tables and matplotlib figures embedded as PNG.

One file, no external assets, written atomically. matplotlib runs on the Agg backend (no display).
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fusion.fileio.atomic import write_text_atomic

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1100px; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; }
th, td { border: 1px solid #ccc; padding: 3px 8px; text-align: right; }
th { background: #f2f2f2; } td:first-child, th:first-child { text-align: left; }
figure { margin: 1em 0; } img { max-width: 100%; } .warn { color: #a40; }
code { background: #f4f4f4; padding: 0 3px; } pre { white-space: pre-wrap; overflow-wrap: anywhere; }
.bar { background: #4a7fb5; height: 0.9em; }
.verdict { border: 2px solid #4a7fb5; background: #f3f7fc; padding: 0.6em 1.2em; margin: 1em 0 1.5em; }
.verdict h2 { margin: 0.2em 0 0.4em; font-size: 1.2em; } .verdict li { margin: 0.2em 0; }
"""


def figure():
    """A new matplotlib figure and axes on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt.subplots


class HtmlReport:
    def __init__(self, title: str):
        self.title = title
        self.parts: list[str] = [f"<h1>{html.escape(title)}</h1>"]

    def heading(self, text: str, level: int = 2) -> None:
        self.parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def paragraph(self, text: str, css: str = "") -> None:
        cls = f' class="{css}"' if css else ""
        self.parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def verdict(self, title: str, lines: Sequence[str], warnings: Sequence[str] = ()) -> None:
        """The box at the top of a report (``id="verdict"``): what a reader decides from."""
        items = "".join(f"<li>{html.escape(x)}</li>" for x in lines)
        items += "".join(f'<li class="warn">{html.escape(x)}</li>' for x in warnings)
        self.parts.append(f'<div class="verdict" id="verdict"><h2>{html.escape(title)}</h2><ul>{items}</ul></div>')

    def items(self, lines: Sequence[str]) -> None:
        self.parts.append("<ul>" + "".join(f"<li>{html.escape(x)}</li>" for x in lines) + "</ul>")

    def code(self, text: str) -> None:
        self.parts.append(f"<pre><code>{html.escape(text)}</code></pre>")

    def table(self, header: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(v))}</td>" for v in r) + "</tr>" for r in rows)
        self.parts.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def figure(self, fig, caption: str = "") -> None:
        """A matplotlib figure, embedded as PNG."""
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(fig)
        self.image(buf.getvalue(), caption)

    def image(self, png: bytes, caption: str = "") -> None:
        """PNG bytes, embedded."""
        data = base64.b64encode(png).decode("ascii")
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self.parts.append(f'<figure><img alt="{html.escape(caption or "plot")}" '
                          f'src="data:image/png;base64,{data}">{cap}</figure>')

    def bars(self, labels: Sequence[str], values: Sequence[float], unit: str, reference: float | None = None) -> None:
        """A horizontal bar chart as an HTML table (no plotting library: instant, and searchable text)."""
        top = max([*values, reference or 0.0, 1e-12])
        rows = []
        for lab, v in zip(labels, values):
            w = 100.0 * v / top
            rows.append(f"<tr><td>{html.escape(str(lab))}</td><td>{sig3(v)}</td><td style=\"width:420px;text-align:left\">"
                        f"<div class=\"bar\" style=\"width:{w:.1f}%\"></div></td></tr>")
        ref = f"<caption>{html.escape(unit)}; overall {sig3(reference)}</caption>" if reference is not None else ""
        self.parts.append(f"<table>{ref}{''.join(rows)}</table>")

    def html(self) -> str:
        return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(self.title)}"
                f"</title><style>{_STYLE}</style></head><body>{''.join(self.parts)}</body></html>\n")

    def write(self, path: str | Path) -> Path:
        return write_text_atomic(path, self.html())


def sig3(v: float, digits: int = 3) -> str:
    """``v`` rounded to 3 significant figures, without an exponent between 1e-3 and 1e5 (``0.968``, ``7.97``,
    ``123``, ``12300``); NaN as a dash."""
    v = float(v)
    if math.isnan(v):
        return "\u2013"
    if math.isinf(v) or v == 0:
        return "inf" if v > 0 else "-inf" if v < 0 else "0"
    r = float(f"{v:.{digits}g}")
    a = abs(r)
    if a >= 1e5 or a < 1e-3:
        return f"{r:.{digits - 1}e}"
    decimals = digits - 1 - math.floor(math.log10(a))
    return f"{r:.{max(decimals, 0)}f}"


def _fmt(v: object) -> str:
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, (float, np.floating)):
        return sig3(v)
    return str(v)
