"""The one reader of the CSV files a user hands hydrojax (tool paths, joint references, run logs).

``read_rows`` checks the file is there, decodes it as UTF-8 (the byte-order mark a spreadsheet
writes dropped; UTF-16 and bytes that are not UTF-8 refused naming where), splits it into CSV
rows and drops the blank lines, keeping each row's line number in the file for the messages of
the format's own checks (its columns, numbers, time axis). ``row_numbers`` reads one data row's
numbers, each format keeping its own wording of the messages.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path


def read_rows(path, error: type[Exception], what: str, *, byte_line: bool = True) -> tuple[str, list]:
    """(path as text, [(line number, [field, ...]), ...] of the non-blank rows) of the CSV file
    ``path``; ``error(message)`` raised for a missing file or text that is not UTF-8, the message
    naming ``what`` (e.g. "log": "save the log as UTF-8"). ``byte_line``: a byte that is not UTF-8
    is named by its line and offset (else by the decoder's reason and offset)."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise error(f"{what} file not found: {path}" + (" (a folder)" if path.is_dir() else ""))
    raw = path.read_bytes()
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise error(f"{src}: UTF-16 text (byte-order mark {raw[:2].hex(' ')}); save the {what} as UTF-8 (or ASCII) CSV")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        line = raw[:err.start].count(b"\n") + 1
        where = (f", line {line}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start})" if byte_line
                 else f": not UTF-8 text ({err.reason} at byte {err.start})")
        raise error(f"{src}{where}; save the {what} as UTF-8 (or ASCII) CSV") from None
    lines = text.splitlines()
    numbered = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]
    rows = list(csv.reader([ln for _, ln in numbered]))
    return src, [(i, row) for (i, _), row in zip(numbered, rows) if any(c.strip() for c in row)]


def row_numbers(src: str, line: int, row: list, width: int, columns, error: type[Exception], *,
                not_number: str, not_finite: str) -> list:
    """[float, ...] of the fields of ``row`` (the CSV row at ``line`` of the file ``src``) at
    ``columns``, (column name, field index) pairs in order; ``error(message)`` raised for a row
    of other than ``width`` fields (the header's), or the first of those fields that is not a
    number or not finite, worded by the templates ``not_number`` and ``not_finite``
    (``str.format``: {where} "src, line N", {name} the column, {value} the field: repr'd for
    not_number, stripped for not_finite)."""
    where = f"{src}, line {line}"
    if len(row) != width:
        raise error(f"{where}: {len(row)} fields, the header has {width}")
    vals = []
    for name, j in columns:
        try:
            x = float(row[j])
        except ValueError:
            raise error(not_number.format(where=where, name=name, value=repr(row[j]))) from None
        if not math.isfinite(x):
            raise error(not_finite.format(where=where, name=name, value=row[j].strip()))
        vals.append(x)
    return vals
