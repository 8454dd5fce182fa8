"""Read a report back as a reader would: its tables cell by cell, its summary sentence by sentence.

Tests look a number up in the cell where the report prints it (by table id, row and column header),
never by searching the whole text for its digits, which any other cell could match.
"""

from __future__ import annotations

import re
from html.parser import HTMLParser


class _Tables(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.summary: list[str] = []
        self._table: str | None = None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None
        self._in_summary = False
        self._item: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if tag == "table":
            self._table = attributes.get("id") or f"table{len(self.tables) + 1}"
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []
        elif tag == "ul" and attributes.get("class") == "summary":
            self._in_summary = True
        elif tag == "li" and self._in_summary:
            self._item = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None and self._table is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None
        elif tag == "li" and self._item is not None:
            self.summary.append(" ".join("".join(self._item).split()))
            self._item = None
        elif tag == "ul":
            self._in_summary = False

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        if self._item is not None:
            self._item.append(data)


def html_tables(document: str) -> dict[str, list[dict[str, str]]]:
    """Every table of an HTML report by id: a list of rows, each a mapping of column header to cell text."""
    parser = _Tables()
    parser.feed(document)
    tables = {}
    for key, rows in parser.tables.items():
        header, *body = rows
        tables[key] = [dict(zip(header, row, strict=True)) for row in body]
    return tables


def markdown_tables(document: str) -> list[list[dict[str, str]]]:
    """Every pipe table of a markdown report, in order, each a list of rows (header -> cell)."""
    tables, lines = [], document.splitlines()
    index = 0
    while index < len(lines):
        if (
            lines[index].startswith("|")
            and index + 1 < len(lines)
            and re.match(r"^\|[-:|]+\|$", lines[index + 1])
        ):
            header = _cells(lines[index])
            index += 2
            rows = []
            while index < len(lines) and lines[index].startswith("|"):
                rows.append(dict(zip(header, _cells(lines[index]), strict=True)))
                index += 1
            tables.append(rows)
        else:
            index += 1
    return tables


def _cells(line: str) -> list[str]:
    parts = re.split(r"(?<!\\)\|", line.strip())[1:-1]
    return [part.strip().replace("\\|", "|") for part in parts]


def summary_items(document: str) -> list[str]:
    """The summary's sentences (``<ul class="summary">``), each with its lead word."""
    parser = _Tables()
    parser.feed(document)
    return parser.summary


def row(table: list[dict[str, str]], column: str, value: str) -> dict[str, str]:
    """The one row whose ``column`` is ``value`` (or starts with it and a space)."""
    found = [r for r in table if r[column] == value or r[column].startswith(value + " ")]
    assert len(found) == 1, f"{len(found)} rows with {column} = {value!r} in {[r[column] for r in table]}"
    return found[0]
