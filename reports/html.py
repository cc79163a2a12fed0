"""A self-contained report.html: tables and figures embedded (PNG as data URIs), no network."""

from __future__ import annotations

import base64
import html
import math
from typing import Any, Sequence

from evade.reports.tables import Table

CSS = """
body{font-family:DejaVu Sans,Arial,sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}
th,td{border:1px solid #bbb;padding:3px 8px}td{text-align:right}td:first-child{text-align:left}
th{background:#eee}.notes{color:#555;font-size:12px}.missing{color:#a40}
img{max-width:100%;border:1px solid #ddd;margin:.5em 0}
"""


def _cell(v: Any) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, float):
        return f"{v:.3f}"
    return html.escape(str(v))


def table_html(t: Table) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in t.columns)
    rows = "".join("<tr>" + "".join(f"<td>{_cell(v)}</td>" for v in row) + "</tr>" for row in t.rows)
    notes = "".join(f"<p class='notes'>{html.escape(n)}</p>" for n in t.notes)
    return f"<h3>{html.escape(t.title)}</h3><table><tr>{head}</tr>{rows}</table>{notes}"


def render(title: str, intro: Sequence[str], tables: Sequence[Table], images: dict[str, bytes],
           missing: Sequence[str]) -> str:
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
             f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1>"]
    parts += [f"<p>{html.escape(line)}</p>" for line in intro]
    if missing:
        parts.append("<p class='missing'>Not in this report: " + html.escape("; ".join(missing)) + "</p>")
    parts += [table_html(t) for t in tables]
    for key, png in images.items():
        b64 = base64.b64encode(png).decode("ascii")
        parts.append(f"<h3>{html.escape(key.replace('_', ' '))}</h3><img alt='{html.escape(key)}' src='data:image/png;base64,{b64}'>")
    parts.append("</body></html>")
    return "\n".join(parts)
