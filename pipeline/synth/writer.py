"""Writing survey files: CSV in chunks (optionally gzip), small TOML files, truth JSON."""

from __future__ import annotations

import datetime as dt
import gzip
import json
from pathlib import Path
from typing import IO

import numpy as np
import polars as pl

from pipeline.vehicle.params import PARAM_NAMES, VehicleParams


class CsvWriter:
    """Appends frames to ``<folder>/<stem>.csv`` (or ``.csv.gz``), header once.

    ``decimals`` rounds columns before writing: polars then prints the shortest decimal,
    so ``330.1`` stays short and nothing turns into scientific notation. NaN is written
    as an empty field (a dropout).
    """

    def __init__(self, folder: Path, stem: str, decimals: dict[str, int], gz: bool = False):
        self.path = folder / (f"{stem}.csv.gz" if gz else f"{stem}.csv")
        self.decimals = decimals
        # mtime 0: the gzip header would otherwise carry the clock, and a seed would not give
        # the same bytes twice
        self._fh: IO[bytes] = (gzip.GzipFile(self.path, "wb", compresslevel=4, mtime=0) if gz
                               else open(self.path, "wb"))
        self._header = True
        self.rows = 0

    def write(self, columns: dict[str, np.ndarray | list]) -> None:
        df = pl.DataFrame(columns)
        df = df.with_columns(pl.col(pl.Float64).fill_nan(None))  # NaN -> empty field
        exprs = [pl.col(c).round(n) for c, n in self.decimals.items() if c in df.columns]
        if exprs:
            df = df.with_columns(exprs)
        df.write_csv(self._fh, include_header=self._header)
        self._header = False
        self.rows += df.height

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> CsvWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_csv(folder: Path, stem: str, columns: dict, decimals: dict[str, int],
              gz: bool = False) -> Path:
    """One-shot CSV."""
    with CsvWriter(folder, stem, decimals, gz) as w:
        w.write(columns)
    return w.path


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, dt.date):
        return v.isoformat()
    return json.dumps(str(v))  # a TOML basic string is a JSON string for our plain ids


def write_toml(path: Path, top: dict, sections: dict[str, dict] | None = None,
               comment: str | None = None) -> Path:
    """A flat TOML file: top-level keys, then ``[section]`` tables."""
    lines = [f"# {comment}"] if comment else []
    lines += [f"{k} = {_toml_value(v)}" for k, v in top.items()]
    for name, table in (sections or {}).items():
        lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in table.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def vehicle_dict(v: VehicleParams) -> dict[str, float]:
    """Every vehicle parameter under its physics.md name (SI units)."""
    return {k: float(getattr(v, k)) for k in PARAM_NAMES}


def write_vehicle_toml(path: Path, v: VehicleParams, comment: str) -> Path:
    return write_toml(path, vehicle_dict(v), comment=comment)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, dt.date):
        return o.isoformat()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def write_json(path: Path, obj: dict) -> Path:
    """Compact JSON (the grid dominates its size). ``dumps`` uses the C encoder; ``dump``
    to a file would not."""
    path.write_text(json.dumps(obj, separators=(",", ":"), default=_json_default,
                               allow_nan=False))
    return path
