"""What the explorer shows, read from the published warehouse and cut into a zoom pyramid.

Every per-milepost series (KE per rail, a pass's measured and modelled h and their residual,
the leading wheels' loads for both stiffness cases) is binned in DuckDB on one milepost grid
(the finest level, bin width ``w0``) as min, max and mean (rms for the residual) per bin.
Coarser levels are made from it in numpy, four bins into one, until a level has at most
``max_bins`` bins over the whole survey. The page draws, at each zoom, the finest level with
at most ``max_bins`` bins in view, so a view costs the same few thousand points whether it
spans 100 m or 1000 km: a min/max envelope never hides a spike, the mean shows the level.

Values are stored as int16 with a scale and offset per array (``-32768`` = no data): the
quantum is 1/65534 of the array's range (0.005 kN/mm of KE, a few µm of h), far below what a
screen shows or the sensor resolves.
"""

from __future__ import annotations

import json
import math
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import duckdb
import numpy as np
import polars as pl

from pipeline.survey import M_PER_MI

NAN_CODE = -32768
FACTOR = 4  # bins per bin of the next coarser level
MAX_BINS = 1200  # per view: a bin a pixel on a 1200 px wide panel (min/max: no spike lost)
DATA_BUDGET_BYTES = 16_000_000  # int16 pyramid before base64; sets the finest bin on long surveys
MIN_BIN_M = 1.0  # the residuals are about 1 m apart: finer bins would be empty
RAILS = ("L", "R")
WHEELS = ("1L", "1R")
CASES = ("constant", "measured")


@dataclass
class Series:
    """One binned series: ``stats`` name -> float64 array over the finest level's bins
    (NaN where empty) and ``count`` samples per bin; ``kind`` of each stat (min, max, mean,
    rms) says how four bins reduce to one."""

    stats: dict[str, np.ndarray]
    kinds: dict[str, str]
    count: np.ndarray


@dataclass
class ExploreData:
    """Everything the page needs. Mileposts in mi; ``w0_m`` the finest bin (m); ``columns``
    column name -> array on the finest grid; ``intervals`` rows of lane, start, end, label,
    colour; ``floors`` rail -> residual noise floor (mm) and ``floor_note`` where it is from."""

    survey: dict
    mp0: float
    w0_m: float
    n0: int
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    kinds: dict[str, str] = field(default_factory=dict)
    counts: dict[str, np.ndarray] = field(default_factory=dict)
    group_of: dict[str, str] = field(default_factory=dict)
    intervals: list[dict] = field(default_factory=list)
    floors: dict[str, float] = field(default_factory=dict)
    floor_note: str = ""
    h_source: str | None = None
    loads_run: str | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def w0_mi(self) -> float:
        return self.w0_m / M_PER_MI


def finest_bin_m(length_m: float, n_arrays: int, budget_bytes: int = DATA_BUDGET_BYTES) -> float:
    """The finest bin (m): ``MIN_BIN_M`` unless the pyramid of ``n_arrays`` int16 arrays over
    ``length_m`` would pass ``budget_bytes`` (a pyramid of factor 4 is 4/3 of its finest
    level); rounded up to 1, 2 or 5 times a power of ten."""
    need = length_m * n_arrays * 2 * FACTOR / (FACTOR - 1) / budget_bytes
    w = max(MIN_BIN_M, need)
    mag = 10 ** math.floor(math.log10(w))
    return float(next(m * mag for m in (1, 2, 5, 10) if m * mag >= w - 1e-12))


def _grid_bins(con: duckdb.DuckDBPyConnection, sql: str, params: list, mp0: float,
               w_mi: float, n: int, value: str, by: str, stats: tuple[str, ...]) -> dict:
    """Bin ``value`` of the rows of ``sql`` (a FROM ... WHERE clause) by milepost on the grid
    and by ``by``: ``{group: Series}``."""
    aggs = {"min": f"min({value})", "max": f"max({value})", "mean": f"avg({value})",
            "rms": f"sqrt(avg({value} * {value}))"}
    q = (f"select {by} as g, cast(floor((milepost - {mp0!r}) / {w_mi!r}) as bigint) as b, "
         + ", ".join(f"{aggs[s]} as {s}" for s in stats)
         + f", count(*) as n {sql} and {value} is not null group by all")
    frame = con.sql(q, params=params).pl()
    out = {}
    for (g,), part in frame.group_by(["g"], maintain_order=True):
        b = part["b"].to_numpy()
        keep = (b >= 0) & (b < n)
        b = b[keep]
        count = np.zeros(n, dtype=np.int64)
        count[b] = part["n"].to_numpy()[keep]
        arrays = {}
        for s in stats:
            a = np.full(n, np.nan)
            a[b] = part[s].cast(pl.Float64).to_numpy()[keep]
            arrays[s] = a
        out[g] = Series(arrays, {s: s for s in stats}, count)
    return out


def reduce_level(values: np.ndarray, count: np.ndarray, kind: str) -> np.ndarray:
    """Four bins into one: min of the mins, max of the maxes, count-weighted mean (or rms)."""
    n = math.ceil(values.size / FACTOR) * FACTOR
    v = np.full(n, np.nan)
    v[:values.size] = values
    c = np.zeros(n)
    c[:count.size] = count
    v, c = v.reshape(-1, FACTOR), c.reshape(-1, FACTOR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-empty groups give NaN
        if kind == "min":
            return np.nanmin(v, axis=1)
        if kind == "max":
            return np.nanmax(v, axis=1)
        w = np.where(np.isnan(v), 0.0, c)
        tot = w.sum(axis=1)
        if kind == "rms":
            s = np.nansum(np.where(w > 0, v * v * w, 0.0), axis=1)
            return np.where(tot > 0, np.sqrt(s / np.where(tot > 0, tot, 1)), np.nan)
        s = np.nansum(np.where(w > 0, v * w, 0.0), axis=1)
        return np.where(tot > 0, s / np.where(tot > 0, tot, 1), np.nan)


def _sum4(count: np.ndarray) -> np.ndarray:
    n = math.ceil(count.size / FACTOR) * FACTOR
    c = np.zeros(n)
    c[:count.size] = count
    return c.reshape(-1, FACTOR).sum(axis=1)


def pyramid(values: np.ndarray, count: np.ndarray, kind: str, n_levels: int) -> list[np.ndarray]:
    """``values`` at the finest level and ``n_levels - 1`` coarser ones."""
    out, c = [values], count.astype(np.float64)
    for _ in range(n_levels - 1):
        out.append(reduce_level(out[-1], c, kind))
        c = _sum4(c)
    return out


def n_levels(n0: int, max_bins: int = MAX_BINS) -> int:
    """Levels from the finest down to one of at most ``max_bins`` bins."""
    k, n = 1, n0
    while n > max_bins:
        n = math.ceil(n / FACTOR)
        k += 1
    return k


def quantise(levels: list[np.ndarray]) -> tuple[list[np.ndarray], float, float]:
    """int16 codes of every level of one array, with ``value = offset + scale * code``."""
    finite = [a[np.isfinite(a)] for a in levels]
    finite = [a for a in finite if a.size]
    lo = float(min(a.min() for a in finite)) if finite else 0.0
    hi = float(max(a.max() for a in finite)) if finite else 1.0
    mid, scale = 0.5 * (lo + hi), max(hi - lo, 1e-9) / 65534.0
    codes = []
    for a in levels:
        c = np.full(a.size, NAN_CODE, dtype=np.int16)
        ok = np.isfinite(a)
        c[ok] = np.clip(np.rint((a[ok] - mid) / scale), -32767, 32767).astype(np.int16)
        codes.append(c)
    return codes, scale, mid


# ------------------------------------------------------------------------------ reading


def _one(con, sql: str, params: list):
    return con.sql(sql, params=params).fetchall()[0]


def _noise_mm(survey: dict) -> float | None:
    try:
        cfg = tomllib.loads((Path(survey["source_dir"]) / "survey.toml").read_text())
        return float(cfg["sensor"]["noise_mm"])
    except (OSError, KeyError, TypeError, ValueError, tomllib.TOMLDecodeError):
        return None


def diagnosis_summary(warehouse: Path, survey_id: str) -> dict | None:
    """``diagnosis.json`` of the survey's current work folder (``trackstiff diagnose``), if
    any (``_work/<survey>/<key>/``, or under ``derived/``)."""
    try:
        entry = json.loads((warehouse / "manifest.json").read_text())["surveys"][survey_id]
        work = warehouse / "_work" / survey_id / entry["key"][:16]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    for path in (work / "diagnosis.json", work / "derived" / "diagnosis.json"):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    return None


def _span(item) -> tuple[float, float] | None:
    """(start, end) mileposts of a diagnosis item: a dict with ``milepost_start`` /
    ``milepost_end`` or a list ``[mp0, mp1, ...]``."""
    try:
        if isinstance(item, dict):
            a, b = float(item["milepost_start"]), float(item["milepost_end"])
        else:
            a, b = float(item[0]), float(item[1])
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return (min(a, b), max(a, b)) if math.isfinite(a) and math.isfinite(b) else None


def diagnosis_intervals(summary: dict | None, rows: list[dict]) -> list[dict]:
    """Lane rows from a diagnosis: the intervals each candidate located (``intervals`` or
    ``located`` of a row, or ``intervals`` in its ``params``), and the unexplained stretches
    (``unexplained`` entries, and each source's ``unexplained_structure`` worst stretches).
    Whatever is absent is skipped: older diagnoses have neither."""
    out = []
    summary = summary or {}
    for row in rows or summary.get("rows") or []:
        found = list(row.get("intervals") or []) + list(row.get("located") or [])
        try:
            params = json.loads(row.get("params") or "{}") if isinstance(
                row.get("params"), str) else (row.get("params") or {})
            found += list(params.get("intervals") or [])
        except (ValueError, AttributeError, TypeError):
            pass
        for item in found:
            span = _span(item)
            if span:
                out.append({"lane": "diagnosis: located", "start": span[0], "end": span[1],
                            "label": f"{row.get('effect')} ({row.get('verdict') or 'located'})",
                            "kind": "located"})
    verdicts = {r.get("effect"): r.get("verdict") for r in (rows or summary.get("rows") or [])
                if isinstance(r, dict)}
    located = summary.get("located") if isinstance(summary.get("located"), dict) else {}
    for effect, rec in located.items():  # diagnosis.json: {effect: {"intervals": [...]}}
        for item in (rec or {}).get("intervals") or [] if isinstance(rec, dict) else []:
            span = _span(item)
            if span:
                out.append({"lane": "diagnosis: located", "start": span[0], "end": span[1],
                            "label": f"{effect} ({verdicts.get(effect) or 'located'})",
                            "kind": "located"})
    for item in summary.get("unexplained") or []:
        what = (item.get("source") or item.get("note") or "") if isinstance(item, dict) else ""
        # one span per entry (older diagnoses), or its worst stretches (``where``)
        spans = [_span(item)] + [_span(w) for w in (item.get("where") or [] if isinstance(
            item, dict) else [])]
        for span in filter(None, spans):
            out.append({"lane": "diagnosis: unexplained", "start": span[0], "end": span[1],
                        "label": f"unexplained {what}".strip(), "kind": "unexplained"})
    for source, sig in (summary.get("unexplained_structure") or {}).items():
        for w in (sig or {}).get("worst_stretches") or []:  # older diagnoses
            span = _span(w)
            if span:
                out.append({"lane": "diagnosis: unexplained", "start": span[0], "end": span[1],
                            "label": f"unexplained structure, {source}", "kind": "unexplained"})
    return out


def read(con: duckdb.DuckDBPyConnection, warehouse: Path, survey_id: str, *,
         budget_bytes: int = DATA_BUDGET_BYTES, progress=None) -> ExploreData:
    """The binned series, intervals and noise floors of one published survey."""
    say = progress or (lambda _m: None)
    sid = [survey_id]
    survey = con.sql("select * from surveys where survey_id = $1", params=sid).pl() \
        .row(0, named=True)
    lo, hi = _one(con, "select min(milepost), max(milepost) from stiffness "
                       "where survey_id = $1", sid)
    lo, hi = float(lo), float(hi)
    res_source = _one(con, "select min(source) from residuals where survey_id = $1 "
                           "and unit = 'mm'", sid)[0]
    sim = _one(con, "select max(model_run_id) from model_runs where survey_id = $1 "
                    "and kind = 'simulation'", sid)[0]
    n_arrays = 6 + (10 if res_source else 0) + (8 if sim else 0)
    w0 = finest_bin_m((hi - lo) * M_PER_MI, n_arrays, budget_bytes)
    w_mi = w0 / M_PER_MI
    n0 = int(math.floor((hi - lo) / w_mi)) + 1
    data = ExploreData(survey, lo, w0, n0, h_source=res_source, loads_run=sim)

    def add(group: str, name: str, series: Series, stat: str) -> None:
        data.columns[name] = series.stats[stat]
        data.kinds[name] = series.kinds[stat]
        data.counts[name] = series.count
        data.group_of[name] = group

    say(f"explore: stiffness, {w0:g} m bins")
    ke = _grid_bins(con, "from stiffness where survey_id = $1 and quality = 'ok'", sid, lo,
                    w_mi, n0, "KE_kN_per_mm", "rail", ("min", "max", "mean"))
    for rail in RAILS:
        if rail in ke:
            for s in ("min", "max", "mean"):
                add("ke", f"ke_{rail}_{s}", ke[rail], s)
    if res_source:
        say(f"explore: residuals of {res_source}")
        where = "from residuals where survey_id = $1 and source = $2 and unit = 'mm'"
        p = [survey_id, res_source]
        meas = _grid_bins(con, where, p, lo, w_mi, n0, "measured", "rail", ("mean",))
        pred = _grid_bins(con, where, p, lo, w_mi, n0, "predicted", "rail", ("mean",))
        resid = _grid_bins(con, where, p, lo, w_mi, n0, "residual", "rail", ("min", "max", "rms"))
        for rail in RAILS:
            if rail in meas:  # the residual's band shows the spread; h its level
                add("h", f"h_{rail}_mean", meas[rail], "mean")
                add("h", f"p_{rail}_mean", pred[rail], "mean")
                for s in ("min", "max", "rms"):
                    add("res", f"r_{rail}_{s}", resid[rail], s)
    else:
        data.notes.append("No extra deflection pass is published for this survey: there is "
                          "no measured h to hold the model against.")
    if sim:
        say("explore: wheel loads")
        where = ("from wheel_loads where survey_id = $1 and model_run_id = $2 "
                 "and wheel in ('1L', '1R')")
        q = _grid_bins(con, where, [survey_id, sim], lo, w_mi, n0, "Q_kN",
                       "wheel || ':' || stiffness_case", ("min", "max", "mean"))
        for wheel in WHEELS:
            for case in CASES:
                if f"{wheel}:{case}" in q:  # the constant case: its mean, beneath the band
                    for s in ("min", "max", "mean") if case == "measured" else ("mean",):
                        add("q", f"q_{wheel}_{case}_{s}", q[f"{wheel}:{case}"], s)
    else:
        data.notes.append("No vehicle simulation is published for this survey: no wheel loads.")
    say("explore: anomalies, features, diagnosis")
    data.intervals = _intervals(con, warehouse, survey_id)
    _floors(con, warehouse, data)
    return data


SEVERITY_COLOUR = {"high": "#d62728", "medium": "#ff7f0e", "low": "#e3c000"}
FEATURE_COLOUR = {"switch": "#1f77b4", "road_crossing": "#7f7f7f", "bridge": "#17becf",
                  "curve": "#bcbd22", "other": "#9467bd"}
LANES = ("features", "anomalies L", "anomalies R", "anomalies both", "diagnosis: located",
         "diagnosis: unexplained")


def lane_levels(rows: list[dict], widths_mi: list[float]) -> list[dict[str, list]]:
    """The lanes' intervals per zoom level: on a level of bin width ``w`` (mi), intervals of
    one lane less than ``w`` apart are merged into one (coloured as its worst member, labelled
    with its counts) and none is drawn narrower than ``w``, so a wide view draws a few hundred
    bars that all show, and the finest level every interval as it is."""
    rank = {c: i for i, c in enumerate(SEVERITY_COLOUR.values())}  # high first
    out = []
    for w in widths_mi:
        cols: dict[str, list] = {k: [] for k in ("lane", "start", "end", "label", "colour",
                                                 "length_m")}
        for lane in LANES:
            mine = sorted((r for r in rows if r["lane"] == lane), key=lambda r: r["start"])
            groups: list[list[dict]] = []
            for r in mine:  # intervals, not samples: a few thousand at most
                if groups and r["start"] <= max(g["end"] for g in groups[-1]) + w:
                    groups[-1].append(r)
                else:
                    groups.append([r])
            for g in groups:
                a, b = min(r["start"] for r in g), max(r["end"] for r in g)
                if b - a < w:
                    c = 0.5 * (a + b)
                    a, b = c - 0.5 * w, c + 0.5 * w
                worst = min(g, key=lambda r: rank.get(r["colour"], len(rank)))
                if len(g) == 1:
                    label = g[0]["label"]
                else:
                    kinds: dict[str, int] = {}
                    for r in g:
                        key = r["label"].split(":")[0]
                        kinds[key] = kinds.get(key, 0) + 1
                    top = sorted(kinds.items(), key=lambda kv: -kv[1])[:4]
                    label = f"{len(g)} intervals: " + ", ".join(f"{n} {k}" for k, n in top) \
                        + (", ..." if len(kinds) > 4 else "")
                cols["lane"].append(lane)
                cols["start"].append(a)
                cols["end"].append(b)
                cols["label"].append(label)
                cols["colour"].append(worst["colour"])
                cols["length_m"].append(
                    (max(r["end"] for r in g) - min(r["start"] for r in g)) * M_PER_MI)
        out.append(cols)
    return out


def _intervals(con, warehouse: Path, survey_id: str) -> list[dict]:
    sid = [survey_id]
    rows = []
    for f in con.sql("select milepost_start, milepost_end, kind, name from features "
                     "where survey_id = $1", params=sid).pl().iter_rows(named=True):
        rows.append({"lane": "features", "start": f["milepost_start"], "end": f["milepost_end"],
                     "label": f"{f['kind']} {f['name'] or ''}".strip(),
                     "colour": FEATURE_COLOUR.get(f["kind"], "#9467bd")})
    an = con.sql("select rail, milepost_start, milepost_end, kind, severity, value, threshold, "
                 "unit, feature from anomalies where survey_id = $1", params=sid).pl()
    for a in an.iter_rows(named=True):
        near = f", near {a['feature']}" if a["feature"] else ""
        rows.append({"lane": f"anomalies {a['rail']}", "start": a["milepost_start"],
                     "end": a["milepost_end"],
                     "label": f"{a['kind']} ({a['severity']}): {a['value']:.4g} against "
                              f"{a['threshold']:.4g} {a['unit']}{near}",
                     "colour": SEVERITY_COLOUR.get(a["severity"], "#999999")})
    diag_rows = []
    if con.sql("select count(*) from duckdb_views() where view_name = 'diagnosis'"
               ).fetchall()[0][0]:
        diag_rows = con.sql("select * from diagnosis where survey_id = $1",
                            params=sid).pl().to_dicts()
    colour = {"located": "#2ca02c", "unexplained": "#8c564b"}
    for d in diagnosis_intervals(diagnosis_summary(warehouse, survey_id), diag_rows):
        rows.append({**d, "colour": colour[d.pop("kind")]})
    for r in rows:
        r["start"], r["end"] = sorted((float(r["start"]), float(r["end"])))
    return rows


def _floors(con, warehouse: Path, data: ExploreData) -> None:
    """The residual's noise floor per rail: the diagnosis's (the final model's residual floor
    of the same source's h channels), else the sensor's noise times sqrt 2 (pass and main run
    each carry it), else none."""
    summary = diagnosis_summary(warehouse, data.survey["survey_id"]) or {}
    for f in summary.get("noise_floor") or []:
        if f.get("source") == data.h_source and f.get("unit") == "mm":
            rail = {"h_left": "L", "h_right": "R"}.get(f.get("channel"))
            if rail and f.get("noise_floor"):
                data.floors[rail] = float(f["noise_floor"])
    if data.floors:
        data.floor_note = "noise floor from the diagnosis (trackstiff diagnose)"
        return
    noise = _noise_mm(data.survey)
    if noise:
        data.floors = {r: noise * math.sqrt(2.0) for r in RAILS}
        data.floor_note = (f"noise floor: the sensor's {noise:g} mm times √2 (pass and main "
                           "run); run trackstiff diagnose for the measured one")
