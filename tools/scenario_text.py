"""Edit a scenario TOML text in place: set keys of one table, keep every other line as it is.

Used where a tool or a test needs a variant of a user's scenario file (the benchmark's control
rate, a test's private ports) without a TOML writer and without losing the file's comments.
"""

from __future__ import annotations

import re

__all__ = ["with_keys"]

_TABLE = re.compile(r"\s*\[([^\[\]]+)\]\s*(#.*)?$")


def _key_of(line: str) -> str | None:
    m = re.match(r"\s*([A-Za-z0-9_-]+)\s*=", line)
    return m.group(1) if m else None


def _depth(text: str) -> int:
    """Open minus closed brackets of a TOML value line, comments and strings aside."""
    text = re.sub(r'"[^"]*"|\'[^\']*\'', "", text).split("#", 1)[0]
    return text.count("[") - text.count("]")


def with_keys(text: str, table: str, values: dict[str, str]) -> str:
    """``text`` with ``[table] key = value`` set for every item of ``values``.

    Parameters
    ----------
    text : str
        A scenario TOML document.
    table : str
        Table name, e.g. ``"network"`` (a plain ``[table]`` header, not an array of tables).
    values : dict
        key -> TOML literal (``"14540"``, ``'"px4"'``, ``"[1.0, 0.0]"``).

    Returns
    -------
    str
        The document with the keys replaced where the table has them, added at the end of
        the table where it has not, and the table appended when the document has none.
    """
    lines = text.splitlines()
    out: list[str] = []
    section: str | None = None
    left = dict(values)
    seen_table = False

    def close_table() -> None:
        if section == table:
            out.extend(f"{k} = {v}" for k, v in left.items())
            left.clear()

    open_brackets = 0  # inside a multi-line array value being replaced
    for line in lines:
        if open_brackets > 0:
            open_brackets += _depth(line)
            continue
        m = _TABLE.match(line)
        if m:
            close_table()
            section = m.group(1).strip()
            seen_table = seen_table or section == table
            out.append(line)
            continue
        key = _key_of(line) if section == table else None
        if key is not None and key in values:
            if key in left:
                out.append(f"{key} = {left.pop(key)}")
            open_brackets = _depth(line.split("=", 1)[1])
            continue  # a repeated key of ours is dropped (the first one carries the value)
        out.append(line)
    close_table()
    if not seen_table:
        out += ["", f"[{table}]"] + [f"{k} = {v}" for k, v in values.items()]
    return "\n".join(out) + "\n"
