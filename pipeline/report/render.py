"""The report's blocks rendered as Markdown and as self-contained HTML."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from pathlib import Path

from pipeline.report.inputs import Table

# ---------------------------------------------------------------- rendering


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def _markdown_table(table: Table) -> str:
    header = "| " + " | ".join(map(_md_cell, table.columns)) + " |"
    rule = "|" + "|".join("---:" if numeric else "---" for numeric in table.numeric) + "|"
    rows = ["| " + " | ".join(_md_cell(cell) for cell in row) + " |" for row in table.rows]
    return "\n".join([header, rule, *rows])


def _markdown_block(block: tuple) -> str:
    kind = block[0]
    if kind == "h1":
        return f"# {block[1]}"
    if kind == "h2":
        return f"## {block[1]}"
    if kind == "h3":
        return f"### {block[1]}"
    if kind == "p":
        return block[1]
    if kind == "verdict":
        return "\n\n".join([block[2], *block[3]])
    if kind in ("items", "notes"):
        return "\n".join(f"- **{lead}** {text}" for lead, text in block[1])
    if kind == "nav":
        return " · ".join(f"[{title}](#{key})" for key, title in block[1])
    if kind == "table":
        return _markdown_table(block[1])
    if kind == "figure":
        figure = block[1]
        return f"![{figure.title}](figures/{figure.name})\n\n*{figure.title}.* {figure.caption}"
    if kind == "details":
        inner = "\n\n".join(_markdown_block(b) for b in block[2])
        return f"<details><summary>{block[1]}</summary>\n\n{inner}\n\n</details>"
    raise ValueError(f"unknown report block {kind!r}")


def _to_markdown(blocks: list[tuple]) -> str:
    return "\n\n".join(_markdown_block(block) for block in blocks) + "\n"


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,"DejaVu Sans",sans-serif;max-width:64rem;
margin:1rem auto;padding:0 1rem;line-height:1.4;color:#1b1b1b;font-size:15px}
h1{font-size:1.5rem;margin:.3rem 0 .5rem}
h2{font-size:1.2rem;margin:1.8rem 0 .5rem;border-bottom:1px solid #ccc;padding-bottom:.15rem}
h3{font-size:1rem;margin:1.2rem 0 .4rem}
.verdict{padding:.45rem .8rem;border-radius:3px;margin:.4rem 0}
.verdict p{margin:.15rem 0}
.reliable{background:#e8f5e9;border-left:5px solid #2e7d32}
.unreliable{background:#ffebee;border-left:5px solid #c62828;font-weight:600}
ul.summary,ul.notes{padding-left:1.2rem;margin:.3rem 0}
ul.summary li,ul.notes li{margin:.2rem 0}
nav{font-size:.9rem;margin:.5rem 0}
nav a{margin-right:.9rem}
table{border-collapse:collapse;font-size:.82rem;margin:.4rem 0 .8rem;max-width:100%}
th{text-align:left;border-bottom:2px solid #888;padding:.2rem .45rem;vertical-align:bottom;font-weight:600}
td{padding:.18rem .45rem;border-bottom:1px solid #e2e2e2;vertical-align:top}
td.num{text-align:right;white-space:nowrap;font-variant-numeric:tabular-nums}
th.num{text-align:right}
table#config td,table#inputs td{font-family:ui-monospace,monospace;font-size:.78rem;overflow-wrap:anywhere}
figure{margin:1rem 0 1.4rem}
figure img{width:100%;height:auto;display:block}
figcaption{font-size:.88rem;color:#333;margin-top:.2rem}
details summary{cursor:pointer;font-weight:600;margin:.3rem 0}
"""


def _html_table(table: Table) -> str:
    def cells(tag: str, values: Sequence[str]) -> str:
        return "".join(
            f"<{tag}{' class=num' if numeric else ''}>{html.escape(value)}</{tag}>"
            for value, numeric in zip(values, table.numeric, strict=True)
        )

    body = "".join(f"<tr>{cells('td', row)}</tr>" for row in table.rows)
    head = f"<thead><tr>{cells('th', table.columns)}</tr></thead>"
    return f"<table id='{table.key}'>{head}<tbody>{body}</tbody></table>"


def _html_block(block: tuple) -> str:
    kind = block[0]
    if kind == "h1":
        return f"<h1>{html.escape(block[1])}</h1>"
    if kind == "h2":
        return f"<h2 id='{block[2]}'>{html.escape(block[1])}</h2>"
    if kind == "h3":
        return f"<h3>{html.escape(block[1])}</h3>"
    if kind == "p":
        return f"<p>{html.escape(block[1])}</p>"
    if kind == "verdict":
        lines = "".join(f"<p>{html.escape(line)}</p>" for line in [block[2], *block[3]])
        return f"<div class='verdict {'reliable' if block[1] else 'unreliable'}'>{lines}</div>"
    if kind in ("items", "notes"):
        items = "".join(
            f"<li><strong>{html.escape(lead)}</strong> {html.escape(text)}</li>" for lead, text in block[1]
        )
        # The summary's list and a section's notes look alike; the class tells the summary apart.
        return f"<ul class='{'summary' if kind == 'items' else 'notes'}'>{items}</ul>"
    if kind == "nav":
        return (
            "<nav>"
            + "".join(f"<a href='#{key}'>{html.escape(title)}</a>" for key, title in block[1])
            + "</nav>"
        )
    if kind == "table":
        return _html_table(block[1])
    if kind == "figure":
        figure = block[1]
        data = base64.b64encode(figure.svg).decode()
        title = html.escape(figure.title)
        return (
            f"<figure id='{html.escape(Path(figure.name).stem)}'><img alt='{title}' "
            f"src='data:image/svg+xml;base64,{data}'><figcaption><strong>{title}.</strong> "
            f"{html.escape(figure.caption)}</figcaption></figure>"
        )
    if kind == "details":
        inner = "\n".join(_html_block(b) for b in block[2])
        return f"<details><summary>{html.escape(block[1])}</summary>\n{inner}\n</details>"
    raise ValueError(f"unknown report block {kind!r}")


def _to_html(blocks: list[tuple], name: str) -> str:
    parts = [
        "<!DOCTYPE html>",
        "<html lang='en'><head><meta charset='utf-8'>",
        "<meta name='viewport' content='width=device-width, initial-scale=1'>",
        f"<title>whip-pipeline report: {html.escape(name)}</title>",
        f"<style>{_CSS}</style>",
        "</head><body>",
        *[_html_block(block) for block in blocks],
        "</body></html>",
    ]
    return "\n".join(parts) + "\n"
