"""Locating and parsing the plain-text tables under ``data/`` (checkout) or ``retinatorch/_data`` (wheel).

Tables are CSV with a header of ``# key: value`` lines (units, source, citation, licence). They are
read on each call (no module-level cache): loaders are cheap and callers keep what they need in
buffers.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

_PKG = Path(__file__).resolve().parents[1]


def data_dir() -> Path:
    """The folder holding the shipped tables: the checkout's ``data/`` or the installed ``_data``."""
    for candidate in (_PKG.parent / "data", _PKG / "_data"):
        if (candidate / "LICENSES.md").is_file():
            return candidate
    raise FileNotFoundError(
        f"retinatorch data tables not found next to the package ({_PKG.parent / 'data'}) or inside it "
        f"({_PKG / '_data'}); reinstall retinatorch"
    )


@dataclass(frozen=True)
class Table:
    """One parsed table: header metadata, column names, numeric columns (float64) and text columns."""

    path: Path
    header: dict
    columns: tuple
    numeric: dict
    text: dict

    def __getitem__(self, column: str) -> np.ndarray:
        if column in self.numeric:
            return self.numeric[column]
        if column in self.text:
            return self.text[column]
        raise KeyError(f"column {column!r} not in {self.path.name}; columns: {list(self.columns)}")

    def matrix(self, columns) -> np.ndarray:
        return np.stack([self.numeric[c] for c in columns], axis=-1)


def read_table(relative_path: str) -> Table:
    path = data_dir() / relative_path
    if not path.is_file():
        raise FileNotFoundError(f"data table {relative_path!r} not found under {data_dir()}")
    header: dict = {}
    with path.open(newline="") as f:
        lines = f.readlines()
    body = []
    for line in lines:
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            header[key.strip()] = value.strip()
        elif line.strip():
            body.append(line)
    rows = list(csv.reader(body))
    columns = tuple(rows[0])
    cols = list(zip(*rows[1:])) if len(rows) > 1 else [() for _ in columns]
    numeric, text = {}, {}
    for name, values in zip(columns, cols):
        try:
            numeric[name] = np.array([float(v) for v in values], dtype=np.float64)
        except ValueError:
            text[name] = np.array(values)
    return Table(path, header, columns, numeric, text)


def load_npz(relative_path: str) -> dict:
    path = data_dir() / relative_path
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def open_saved_npz(path, writer: str):
    """Open an archive a layer's ``save`` wrote, from its path with or without the ``.npz`` suffix.

    Args:
        path: the file, as given to ``save`` (with or without ``.npz``).
        writer: the method that writes such files, named in the error (e.g. ``"ConeMosaic.save"``).

    Returns:
        ``(path, archive)``: the resolved path and the open ``np.load`` archive (no pickles), to use as a context.

    Raises:
        ValueError: the file is missing or is not an ``.npz`` archive, naming it and ``writer``.
    """
    path = Path(path)
    if not path.exists() and not str(path).endswith(".npz") and Path(str(path) + ".npz").exists():
        path = Path(str(path) + ".npz")
    try:
        return path, np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is not a mosaic written by {writer} ({type(e).__name__}: {e})") from None
