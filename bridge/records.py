"""Ground-truth time series: one CSV format shared by the reference run and the plant.

File ``truth.csv``: a header line, then one row per control sample, written and
flushed as the run goes (a killed run leaves every complete row readable; the plant
flushes a few times a wall second, after the vehicles' tlogs).
Columns, all in the paper's frames (``loadshare.bridge.frames``):

==================  ==============================================================
``t_s``             simulation time [s]
``qw qx qy qz``     payload attitude q_IB, body FLU → world NWU
``wx wy wz``        body rate ω_IB [rad/s, body FLU]
``r{i}_x/y/z``      AM i position r_i [m, body FLU, from the true COM]
``v{i}_x/y/z``      AM i velocity ṙ_i [m/s, body FLU]
==================  ==============================================================

Floats are written as Python's shortest round-trip ``repr``, so a file reproduces the
in-memory trajectory exactly.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Trajectory", "TruthRecorder", "load_truth", "truth_columns"]


def truth_columns(n: int) -> list[str]:
    """Column names of a truth file for n AMs."""
    cols = ["t_s", "qw", "qx", "qy", "qz", "wx", "wy", "wz"]
    cols += [f"r{i}_{a}" for i in range(n) for a in "xyz"]
    cols += [f"v{i}_{a}" for i in range(n) for a in "xyz"]
    return cols


@dataclass
class Trajectory:
    """A sampled run; shapes use T samples and n AMs."""

    t: np.ndarray
    """Time [s], (T,)."""
    q: np.ndarray
    """q_IB [w, x, y, z], (T, 4)."""
    omega: np.ndarray
    """ω [rad/s, body], (T, 3)."""
    r: np.ndarray
    """r_i [m, body], (T, n, 3)."""
    v: np.ndarray
    """ṙ_i [m/s, body], (T, n, 3)."""

    @property
    def n(self) -> int:
        """Number of AMs."""
        return self.r.shape[1]

    def rows(self) -> np.ndarray:
        """The trajectory as a (T, columns) array in truth-file order."""
        T = len(self.t)
        return np.hstack([self.t[:, None], self.q, self.omega, self.r.reshape(T, -1), self.v.reshape(T, -1)])

    @classmethod
    def from_rows(cls, rows: np.ndarray, n: int) -> "Trajectory":
        """Inverse of :meth:`rows`."""
        rows = np.atleast_2d(rows)
        T = rows.shape[0]
        return cls(
            t=rows[:, 0].copy(),
            q=rows[:, 1:5].copy(),
            omega=rows[:, 5:8].copy(),
            r=rows[:, 8 : 8 + 3 * n].reshape(T, n, 3).copy(),
            v=rows[:, 8 + 3 * n : 8 + 6 * n].reshape(T, n, 3).copy(),
        )


class TruthRecorder:
    """Append rows to a truth CSV, writing them out every ``flush_every`` rows.

    Rows wait in memory until then (or until :meth:`flush`), so that nothing but the
    owner's flushes puts rows into the file: the plant flushes its tlogs first, and a
    killed plant never leaves truth rows that its tlogs do not hold. Use as a context
    manager; ``close`` flushes.
    """

    def __init__(self, path: str | Path, n: int, flush_every: int | None = 1):
        self.path = Path(path)
        self.n = n
        self.flush_every = None if flush_every is None else max(1, int(flush_every))
        """Rows per automatic write-out (None: only :meth:`flush` writes)."""
        self._f: io.TextIOBase = open(self.path, "w", encoding="ascii")
        self._f.write(",".join(truth_columns(n)) + "\n")
        self._f.flush()
        self._rows: list[str] = []
        self.rows_written = 0

    def write(self, t: float, q: np.ndarray, omega: np.ndarray, r: np.ndarray, v: np.ndarray) -> None:
        """Append one sample (units and frames as in the module docstring)."""
        vals = np.concatenate([[t], q, omega, np.ravel(r), np.ravel(v)]).tolist()
        self._rows.append(",".join(map(repr, vals)))
        self.rows_written += 1
        if self.flush_every is not None and len(self._rows) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Push the rows held so far to the OS."""
        if self._rows:
            self._f.write("\n".join(self._rows) + "\n")
            self._rows.clear()
        self._f.flush()

    def close(self) -> None:
        """Flush and close."""
        if not self._f.closed:
            self.flush()
            self._f.close()

    def __enter__(self) -> "TruthRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def load_truth(path: str | Path) -> Trajectory:
    """Read a truth CSV (complete rows only; a torn last line is ignored).

    Raises
    ------
    ValueError
        If the header is not a truth header.
    """
    text = Path(path).read_text(encoding="ascii")
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines.pop()  # a row is complete only with its newline (a killed run may leave a torn one)
    if not lines or not lines[0].startswith("t_s,qw"):
        raise ValueError(f"{path} is not a truth file (header {lines[:1]})")
    header = lines[0].split(",")
    n = (len(header) - 8) // 6
    if truth_columns(n) != header:
        raise ValueError(f"{path}: unexpected truth header")
    rows = []
    for line in lines[1:]:
        parts = line.split(",")
        if len(parts) != len(header):
            break  # torn last row of a killed run
        rows.append([float(x) for x in parts])
    arr = np.array(rows, dtype=float).reshape(-1, len(header))
    return Trajectory.from_rows(arr, n)
