"""Self-contained HTML pages with embedded plots: what basecal's reports share.

A page is one file: CSS inline, plots as base64 PNG ``<img class=plot>``, no
scripts and no external resources, so it opens anywhere and a headless
browser's screenshot shows exactly what a user sees. matplotlib is imported
inside :func:`canvas` (object-oriented API on the Agg canvas; pyplot's global
state is not touched).
"""

from __future__ import annotations

import base64
import html
import io
import math

__all__ = ["PLOT_SIZE_PX", "PLOT_DPI", "CSS", "canvas", "png_bytes", "img_tag", "esc", "num", "table", "page"]

#: Size of every plot, (width, height) px; pages show them at this size.
PLOT_SIZE_PX = (640, 400)
#: Resolution the plots are drawn at.
PLOT_DPI = 80

CSS = """
body { font-family: 'DejaVu Sans', Arial, sans-serif; margin: 16px 24px; color: #222; background: #fff; }
h1 { font-size: 22px; margin: 0 0 8px 0; } h2 { font-size: 18px; margin: 22px 0 8px 0; }
h3 { font-size: 15px; margin: 14px 0 6px 0; }
table { border-collapse: collapse; font-size: 12px; margin: 6px 0 12px 0; }
td, th { border: 1px solid #bbb; padding: 2px 6px; text-align: right; }
th { background: #eee; } td.l, th.l { text-align: left; }
.plots { display: grid; grid-template-columns: repeat(2, 640px); gap: 12px; }
figure { margin: 0; } figcaption { font-size: 11px; color: #555; }
img.plot { display: block; width: 640px; height: 400px; }
.bad { color: #b00; font-weight: bold; } .ok { color: #070; }
ul { font-size: 13px; } p.note { font-size: 12px; color: #444; max-width: 1290px; }
"""


def canvas(size_px: tuple[int, int] = PLOT_SIZE_PX, dpi: int = PLOT_DPI):
    """A matplotlib Figure on the Agg canvas, ``size_px`` (width, height) at ``dpi``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size_px
    fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig, dpi: int = PLOT_DPI) -> bytes:
    """The figure as PNG bytes (no timestamp metadata: the same figure gives the same bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None})
    return buf.getvalue()


def esc(x) -> str:
    return html.escape(str(x))


def num(x, fmt: str = "{:.4g}") -> str:
    """A number for a table cell; ``-`` for None, NaN and infinities."""
    try:
        return fmt.format(x) if x is not None and math.isfinite(float(x)) else "-"
    except (TypeError, ValueError):
        return esc(x)


def img_tag(png: bytes, caption: str, size_px: tuple[int, int] = PLOT_SIZE_PX) -> str:
    """A ``<figure>`` with the PNG embedded and its caption."""
    w, h = size_px
    b64 = base64.b64encode(png).decode("ascii")
    return (f"<figure><img class=plot width={w} height={h} alt=\"{esc(caption)}\" "
            f"src=\"data:image/png;base64,{b64}\"><figcaption>{esc(caption)}</figcaption></figure>")


def table(head: list, rows: list[list], left: int = 1) -> str:
    """An HTML table; the first ``left`` columns left-aligned. Cells are escaped (use :func:`num` first)."""
    def cell(tag, k, c):
        return f"<{tag}{' class=l' if k < left else ''}>{esc(c)}</{tag}>"

    return ("<table><tr>" + "".join(cell("th", k, h) for k, h in enumerate(head)) + "</tr>"
            + "".join("<tr>" + "".join(cell("td", k, c) for k, c in enumerate(r)) + "</tr>" for r in rows)
            + "</table>")


def page(title: str, body: list[str]) -> str:
    """The whole document."""
    return "\n".join(["<!DOCTYPE html><html lang=en><head><meta charset=utf-8>", f"<title>{esc(title)}</title>",
                      f"<style>{CSS}</style></head><body>", *body, "</body></html>"])
