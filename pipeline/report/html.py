"""HTML building blocks of the report: escaping, inline PNG figures, tables, sections, the page.

Everything returns ``str``; nothing reads or writes files. The page is self-contained: CSS in
a ``<style>`` element, figures as ``data:image/png;base64`` URIs, links only to anchors of the
page itself, no script. A section is a :class:`Section` (anchor id, title, body HTML);
:func:`page` lays them out under a table of contents.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import polars as pl
from matplotlib.figure import Figure

DPI = 110  # 10 in wide figures -> 1100 px: sharp on a laptop screen, ~100-200 kB each
LONG_TOKEN = 24  # a cell word longer than this (JSON, ids) may break anywhere: tables wrap
DENSE_COLUMNS = 12

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #222;
       max-width: 1180px; margin: 0 auto; padding: 0 1.2em 3em; line-height: 1.4; }
h1 { font-size: 1.6em; margin: 0.8em 0 0.2em; }
h2 { font-size: 1.3em; border-bottom: 2px solid #ccc; padding-bottom: 0.2em; margin-top: 1.8em; }
h3 { font-size: 1.05em; margin: 1.2em 0 0.4em; }
nav ol { columns: 2; margin: 0.4em 0 1em; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.86em; max-width: 100%; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; vertical-align: top;
         overflow-wrap: break-word; }
th { background: #f0f0f0; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.long { overflow-wrap: anywhere; }
table.dense { font-size: 0.76em; }
table.dense th, table.dense td { padding: 0.15em 0.3em; }
td.wide { min-width: 16em; }
tr:nth-child(even) td { background: #fafafa; }
dl.meta { display: grid; grid-template-columns: max-content auto; gap: 0.15em 1em;
          font-size: 0.9em; }
dl.meta dt { font-weight: 600; }
dl.meta dd { margin: 0; }
figure { margin: 0.8em 0 1.4em; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: 0.86em; color: #444; margin-top: 0.3em; }
p.note { font-size: 0.9em; color: #555; background: #f7f7f2; border-left: 3px solid #cc9;
         padding: 0.3em 0.7em; }
code { font-size: 0.9em; word-break: break-all; }
.sev-high { color: #b00; font-weight: 600; }
.sev-medium { color: #c60; font-weight: 600; }
.sev-low { color: #777; }
footer { margin-top: 3em; font-size: 0.8em; color: #777; }
"""


@dataclass(frozen=True)
class Section:
    """One block of the page: ``id`` (the anchor, also the test's handle), ``title`` and
    ``body`` (HTML, trusted: built by this module's functions)."""

    id: str
    title: str
    body: str


@dataclass(frozen=True)
class Column:
    """A table column: frame column ``name``, ``header`` text, ``fmt`` (value -> text; default
    ``str``), ``numeric`` (right-aligned) and ``css`` (value -> class name of the cell, or None)."""

    name: str
    header: str
    fmt: Callable[[Any], str] | None = None
    numeric: bool = False
    css: Callable[[Any], str | None] | None = None


def esc(value: Any) -> str:
    """``value`` as HTML text (None -> empty); feature names and ids are free text."""
    return "" if value is None else html.escape(str(value), quote=True)


def fixed(digits: int) -> Callable[[Any], str]:
    """A formatter with ``digits`` decimals; None and NaN give an empty cell."""

    def fmt(v: Any) -> str:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return ""
        return f"{v:.{digits}f}"

    return fmt


def png_bytes(fig: Figure, dpi: int = DPI) -> bytes:
    """``fig`` rendered as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def png_data_uri(fig: Figure, dpi: int = DPI) -> str:
    """``fig`` as a ``data:image/png;base64,...`` URI (inlined: the page needs no other file)."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(fig, dpi)).decode("ascii")


def figure(fig: Figure, caption: str, *, alt: str | None = None, dpi: int = DPI) -> str:
    """A ``<figure>`` with the rendered PNG inline and ``caption`` (HTML, trusted)."""
    alt_text = esc(alt or _strip_tags(caption))
    return (f'<figure><img alt="{alt_text}" src="{png_data_uri(fig, dpi)}">'
            f"<figcaption>{caption}</figcaption></figure>")


def _strip_tags(text: str) -> str:
    out, inside = [], False
    for ch in text:
        if ch == "<":
            inside = True
        elif ch == ">":
            inside = False
        elif not inside:
            out.append(ch)
    return "".join(out)


def table(df: pl.DataFrame, columns: Sequence[Column], *, table_id: str | None = None,
          caption: str | None = None) -> str:
    """``df`` as an HTML table of ``columns`` (every row; cells escaped)."""
    head = "".join(f"<th>{esc(c.header)}</th>" for c in columns)
    rows = []
    values = {c.name: df[c.name].to_list() for c in columns}
    for i in range(df.height):
        cells = []
        for c in columns:
            v = values[c.name][i]
            raw = (c.fmt or default_fmt)(v)
            text = esc(raw)
            long = "long" if max(map(len, raw.split()), default=0) > LONG_TOKEN else None
            classes = [k for k in ("num" if c.numeric else None, c.css(v) if c.css else None,
                                   long) if k]
            cls = f' class="{" ".join(classes)}"' if classes else ""
            cells.append(f"<td{cls}>{text}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    tid = f' id="{esc(table_id)}"' if table_id else ""
    if len(columns) > DENSE_COLUMNS:  # many columns: smaller type, so the table fits the page
        tid += ' class="dense"'
    cap = f"<caption>{esc(caption)}</caption>" if caption else ""
    return (f"<table{tid}>{cap}<thead><tr>{head}</tr></thead><tbody>" + "".join(rows)
            + "</tbody></table>")


def capped_table(df: pl.DataFrame, columns: Sequence[Column], n: int, *, what: str,
                 where: str, table_id: str | None = None) -> str:
    """The first ``n`` rows of ``df`` (already in reading order) as a table, with a note
    saying how many rows there are and where the rest are (``where``, HTML): a long survey's
    section stays short."""
    note = ""
    if df.height > n:
        note = paragraph(f"The first {n} of {df.height} {esc(what)} ({where}); every row is in "
                         "the warehouse.", note=True)
    return note + table(df.head(n), columns, table_id=table_id)


def default_fmt(v: Any) -> str:
    """A cell's text when its column gives no formatter: floats to 3 significant digits,
    lists comma-separated, None empty."""
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.3g}"
    if isinstance(v, list):
        return ", ".join(str(x) for x in v)
    return str(v)


def definition_list(items: Iterable[tuple[str, Any]]) -> str:
    """``<dl>`` of (label, value) pairs, values escaped; None values are left out."""
    body = "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in items if v is not None)
    return f'<dl class="meta">{body}</dl>'


def paragraph(text: str, *, note: bool = False) -> str:
    """``<p>`` of HTML ``text`` (trusted); ``note`` styles it as an aside."""
    return f'<p class="note">{text}</p>' if note else f"<p>{text}</p>"


def section_html(section: Section) -> str:
    return (f'<section id="{esc(section.id)}" class="report-section">'
            f"<h2>{esc(section.title)}</h2>{section.body}</section>")


def page(title: str, sections: Sequence[Section], *, footer: str = "",
         generated_at: dt.datetime | None = None) -> str:
    """The whole document: ``title``, a table of contents, every section, a footer."""
    when = (generated_at or dt.datetime.now(dt.UTC)).strftime("%Y-%m-%d %H:%M UTC")
    toc = "".join(f'<li><a href="#{esc(s.id)}">{esc(s.title)}</a></li>' for s in sections)
    body = "".join(section_html(s) for s in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{esc(title)}</h1><nav><ol>{toc}</ol></nav>{body}"
            f"<footer>Generated {esc(when)}. {footer}</footer></body></html>\n")
