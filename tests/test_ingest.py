"""Ingest: raw CSV / CSV.gz to validated Parquet with every rejected row quarantined.

Every test checks the exact file / line / column reported, that rows in = valid + rejected, and
that the valid rows are exactly the good ones. The multi-batch test compares against a plain
Python reference (csv + float, one row at a time), an oracle independent of the polars code.
"""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from polars.testing import assert_frame_equal

import pipeline.ingest as ingest
from pipeline.errors import SurveyError
from pipeline.ingest import REJECTED_SCHEMA, ingest_csv, valid_schema
from schemas.raw import DEFLECTION, FEATURES, GEOMETRY, MONOTONIC, TAGS, WHEEL_LOADS

HEADER = "t_s,odometer_m,speed_mps,h_left_mm,h_right_mm"


def _write(path: Path, text: str) -> Path:
    if path.name.endswith(".gz"):
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


def _good_rows(n: int, t0: float = 0.0) -> list[str]:
    return [f"{t0 + 0.01 * i:.2f},{0.25 * i:.2f},20.0,{327 + 0.1 * (i % 7):.1f},327.5"
            for i in range(n)]


def _run(tmp_path: Path, name: str, text: str, table=DEFLECTION, **kw):
    src = _write(tmp_path / name, text)
    res = ingest_csv(src, table, tmp_path / "out" / "valid.parquet",
                     tmp_path / "out" / "rejected.parquet", display_name=name, **kw)
    valid = pl.read_parquet(res.valid_path)
    rejected = pl.read_parquet(res.rejected_path)
    assert res.n_rows_in == res.n_valid + res.n_rejected
    # every data line is in exactly one of the two, by its line number (header = line 1)
    assert valid.columns[0] == "row"
    lines = sorted(valid["row"].to_list() + rejected["row"].unique().to_list())
    assert lines == list(range(2, 2 + res.n_rows_in))
    valid = valid.drop("row")
    assert valid.height == res.n_valid
    assert rejected["row"].n_unique() == res.n_rejected  # one record per rejected row
    assert rejected["file"].to_list() == [name] * rejected.height
    return res, valid, rejected


def _error(tmp_path: Path, name: str, data: bytes | str, table=DEFLECTION,
           **kw) -> SurveyError:
    src = tmp_path / name
    src.write_bytes(data if isinstance(data, bytes) else data.encode())
    out = tmp_path / "out"
    with pytest.raises(SurveyError) as info:
        ingest_csv(src, table, out / "valid.parquet", out / "rejected.parquet", display_name=name,
                   **kw)
    err = info.value
    assert "\n" not in str(err) and str(err).startswith(name)
    assert not out.exists() or not any(out.iterdir())  # nothing partial, no temp files left
    return err


# ------------------------------------------------------------------------------ whole file


def test_missing_required_column_names_it_and_the_present_ones(tmp_path):
    err = _error(tmp_path, "deflection.csv", "t_s,odometer_m,speed_mps,h_left_mm\n0,0,20,327\n")
    assert err.row == 1
    assert "missing required column h_right_mm" in err.message
    assert "columns present: t_s, odometer_m, speed_mps, h_left_mm" in err.message


def test_empty_file_and_header_only_file(tmp_path):
    assert "is empty (no header line)" in _error(tmp_path, "deflection.csv", b"").message
    err = _error(tmp_path, "deflection.csv", HEADER + "\n")
    assert err.message == "has a header but no data rows"
    err = _error(tmp_path, "deflection.csv", HEADER + "\n\n\n")  # blank lines are not data
    assert err.message == "has a header but no data rows"


def test_missing_file(tmp_path):
    with pytest.raises(SurveyError, match="file not found") as info:
        ingest_csv(tmp_path / "nope.csv", DEFLECTION, tmp_path / "v.parquet",
                   tmp_path / "r.parquet", display_name="nope.csv")
    assert info.value.file == "nope.csv"


def test_duplicate_column(tmp_path):
    err = _error(tmp_path, "deflection.csv", HEADER + ",t_s\n0,0,20,327,327,0\n")
    assert (err.row, err.column) == (1, "t_s")
    assert "duplicate column name (columns 1 and 6)" in err.message


@pytest.mark.parametrize("batch_rows", [1_000_000, 500])  # 500: many chunks, helper threads
def test_truncated_gzip_names_the_file_and_writes_nothing(tmp_path, batch_rows):
    text = "\n".join([HEADER, *_good_rows(20000)]) + "\n"
    full = gzip.compress(text.encode())
    err = _error(tmp_path, "deflection.csv.gz", full[: len(full) // 2], batch_rows=batch_rows)
    assert err.file == "deflection.csv.gz" and "truncated gzip stream" in err.message
    bad = bytearray(full)
    bad[-6] ^= 0xFF  # corrupt the CRC
    err = _error(tmp_path, "deflection.csv.gz", bytes(bad))
    assert "corrupt gzip data" in err.message
    err = _error(tmp_path, "deflection.csv.gz", text)  # not compressed at all
    assert "is not gzip-compressed" in err.message


def test_existing_outputs_survive_a_failed_ingest(tmp_path):
    _run(tmp_path, "deflection.csv", "\n".join([HEADER, *_good_rows(5)]) + "\n")
    before = (tmp_path / "out" / "valid.parquet").read_bytes()
    text = "\n".join([HEADER, *_good_rows(20000)]) + "\n"
    data = gzip.compress(text.encode())
    (tmp_path / "d.csv.gz").write_bytes(data[:-100])
    with pytest.raises(SurveyError, match="truncated gzip"):
        ingest_csv(tmp_path / "d.csv.gz", DEFLECTION, tmp_path / "out" / "valid.parquet",
                   tmp_path / "out" / "rejected.parquet")
    assert (tmp_path / "out" / "valid.parquet").read_bytes() == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["rejected.parquet",
                                                                    "valid.parquet"]


def _run_bytes(tmp_path: Path, name: str, data: bytes, table=DEFLECTION, **kw):
    (tmp_path / name).write_bytes(data)
    res = ingest_csv(tmp_path / name, table, tmp_path / "out" / "valid.parquet",
                     tmp_path / "out" / "rejected.parquet", display_name=name, **kw)
    return res, pl.read_parquet(res.valid_path), pl.read_parquet(res.rejected_path)


def test_a_line_that_is_not_utf8_is_quarantined_with_its_line_and_column(tmp_path):
    data = ("milepost_start,milepost_end,kind,name\n1.0,1.1,switch,SW-1\n"
            "1.2,1.3,bridge,Caf\xe9 bridge\n1.4,1.5,curve,C-1\n").encode("latin-1")
    res, valid, rej = _run_bytes(tmp_path, "features.csv", data, table=FEATURES)
    assert valid["name"].to_list() == ["SW-1", "C-1"]
    assert rej.select("row", "column", "reason").rows() == [
        (3, "name", "not UTF-8 text (byte 0xe9); save the file as UTF-8")]
    assert json.loads(rej["raw"][0]) == {"_text": "1.2,1.3,bridge,Caf\\xe9 bridge"}
    (tmp_path / "u16").mkdir()
    err = _error(tmp_path / "u16", "features.csv", "milepost_start,kind\n".encode("utf-16"),
                 FEATURES)
    assert "UTF-16" in err.message


@pytest.mark.parametrize("batch_rows", [1_000_000, 3])
def test_garbage_appended_to_a_file_is_its_own_rejected_line(tmp_path, batch_rows):
    """80 random bytes as a last line used to refuse the whole file, at a wrong line, with the
    bytes in the message."""
    rows = _good_rows(60)
    rng = np.random.default_rng(1)
    junk = bytes(b for b in rng.integers(0, 256, 80).tolist() if b not in (10, 13))
    data = ("\n".join([HEADER, *rows]) + "\n").encode() + junk + b"\n"
    res, valid, rej = _run_bytes(tmp_path, "deflection.csv", data, batch_rows=batch_rows)
    assert (res.n_rows_in, res.n_valid) == (61, 60)
    assert rej["row"].to_list() == [62]
    assert rej["reason"][0].startswith("not UTF-8 text (byte 0x")


def test_a_quoted_newline_quarantines_its_lines_at_the_right_line(tmp_path):
    text = ("milepost_start,milepost_end,kind,name\n1.0,1.1,switch,SW-1\n"
            '1.2,1.3,bridge,"BR-1\nnorth end"\n1.4,1.5,curve,C-1\n1.6,1.7,other,"open\n')
    res, valid, rej = _run(tmp_path, "features.csv", text, table=FEATURES)
    assert valid["name"].to_list() == ["SW-1", "C-1"]
    assert rej.select("row", "reason").rows() == [
        (3, "a quoted field starts here and ends on line 4 (a newline inside quotes: one "
            "record per line is needed)"),
        (4, "inside the quoted field that starts on line 3"),
        (6, "a quoted field starts here and is never closed (a newline inside quotes: one "
            "record per line is needed)")]


def test_cr_only_line_ends_name_the_file(tmp_path):
    text = "\r".join([HEADER, *_good_rows(5)]) + "\r"
    err = _error(tmp_path, "deflection.csv", text.encode())
    assert str(err) == ("deflection.csv, line 1: has CR-only line ends (old Mac style); save "
                        "it with LF or CRLF line ends")


# ------------------------------------------------------------------------------ rows


def test_non_numeric_value_is_quarantined_with_line_and_column(tmp_path):
    rows = _good_rows(6)
    rows[3] = rows[3].replace("20.0", "fast")  # line 5
    rows[4] = rows[4].replace("327.5", "nan")  # line 6: "nan" text is not a number
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert (res.n_rows_in, res.n_valid, res.n_rejected) == (6, 4, 2)
    assert rej.select("row", "column").rows() == [(5, "speed_mps"), (6, "h_right_mm")]
    assert rej["reason"].to_list() == ["speed_mps 'fast' is not a number",
                                       "h_right_mm 'nan' is not a number"]
    assert json.loads(rej["raw"][0]) == dict(zip(HEADER.split(","), rows[3].split(","),
                                                 strict=True))
    assert valid["t_s"].to_list() == pytest.approx([0.0, 0.01, 0.02, 0.05])


def test_time_going_backwards(tmp_path):
    rows = _good_rows(40)
    rows[3] = "0.015" + rows[3][4:]  # line 5: after 0.02 on line 4
    rows[4] = "0.02" + rows[4][4:]  # line 6: repeats line 4's time
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert rej.select("row", "column").rows() == [(5, "t_s"), (6, "t_s")]
    assert rej["reason"].to_list() == [
        "t_s 0.015 is not after 0.02 on line 4, the previous valid row (time going backwards)",
        "t_s 0.02 is not after 0.02 on line 4, the previous valid row (time repeated)",
    ]
    assert valid["t_s"].to_list()[:4] == pytest.approx([0.0, 0.01, 0.02, 0.05])


def test_a_time_glitch_is_quarantined_alone(tmp_path):
    """One t_s of 99999 used to reject every row after it (none comes later): now that row
    only, whichever way the file is cut into chunks."""
    rows = _good_rows(300)
    rows[99] = "99999" + rows[99][4:]  # line 101: jumps ahead, the next rows come back
    rows[199] = "0.5" + rows[199][4:]  # line 201: drops back, the next rows go on
    rows[250], rows[251] = "88888" + rows[250][4:], "88888.5" + rows[251][4:]  # a burst of two
    text = "\n".join([HEADER, *rows]) + "\n"
    outs = [_run(tmp_path, "deflection.csv", text, batch_rows=b) for b in (1_000_000, 7, 1)]
    for res, valid, rej in outs:
        assert rej.select("row", "column").rows() == [(101, "t_s"), (201, "t_s"), (252, "t_s"),
                                                      (253, "t_s")]
        assert rej["reason"][0] == ("t_s 99999 is later than the rows after it (a glitch: time "
                                    "jumps ahead and back; the rows around it are kept)")
        assert rej["reason"][1] == ("t_s 0.5 is earlier than the rows before it (a glitch: "
                                    "time drops and comes back; the rows around it are kept)")
        assert res.n_valid == 296
        assert (np.diff(valid["t_s"].to_numpy()) > 0).all()
        assert_frame_equal(valid, outs[0][1])


def test_a_glitch_on_the_first_or_last_row(tmp_path):
    rows = _good_rows(40)
    rows[0] = "99999" + rows[0][4:]  # line 2: the whole file used to be refused
    rows[-1] = "0.001" + rows[-1][4:]  # the last line drops back: nothing after it to judge
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert rej["row"].to_list() == [2, 41]
    assert "glitch" in rej["reason"][0] and "glitch" in rej["reason"][1]


def test_a_clock_reset_still_rejects_what_comes_before_the_last_valid_time(tmp_path):
    rows = _good_rows(100) + _good_rows(100)  # the clock starts again at 0 on line 102
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert res.n_valid + res.n_rejected == 200 and res.n_rejected >= 99
    assert (np.diff(valid["t_s"].to_numpy()) > 0).all()


def test_several_problems_one_record_first_column_all_reasons(tmp_path):
    rows = _good_rows(3)
    rows[1] = "0.01,0.25,-3,,5000"
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert rej.select("row", "column").rows() == [(3, "speed_mps")]
    assert rej["reason"][0] == "speed_mps -3 is below 0 m/s; h_right_mm 5000 is above 2000 mm"
    assert valid.height == 2


@pytest.mark.parametrize("long_line", [True, False])  # a long line sends polars to the exact path
def test_wrong_field_count_is_a_rejected_row(tmp_path, long_line):
    rows = _good_rows(5)
    if long_line:
        rows[1] = rows[1] + ",9"  # line 3: one field too many
    rows[3] = ",".join(rows[3].split(",")[:3])  # line 5: two short
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    want = [(3, None, "line has 6 fields, the header has 5")] if long_line else []
    want.append((5, None, "line has 3 fields, the header has 5"))
    assert rej.select("row", "column", "reason").rows() == want
    assert json.loads(rej["raw"][-1]) == {"_text": rows[3]}
    t_want = [0.0, 0.02, 0.04] if long_line else [0.0, 0.01, 0.02, 0.04]
    assert valid["t_s"].to_list() == pytest.approx(t_want)


def test_blank_line_is_a_rejected_row(tmp_path):
    rows = _good_rows(4)
    text = "\n".join([HEADER, *rows[:2], "", *rows[2:]]) + "\n\n"
    res, valid, rej = _run(tmp_path, "deflection.csv", text)
    assert rej.select("row", "column", "reason").rows() == [
        (4, None, "empty line (no values)"), (7, None, "empty line (no values)")]
    assert valid.height == 4 and res.n_rows_in == 6


def test_dropouts_kept_as_nulls_and_empty_required_rejected(tmp_path):
    rows = _good_rows(4)
    rows[1] = "0.01,0.25,20.0,,327.5"  # h_left dropout: allowed
    rows[2] = "0.02,0.50,20.0,  ,"  # both dropouts (spaces only = empty)
    rows[3] = "0.03,,20.0,327.0,327.5"  # odometer may not be empty
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]) + "\n")
    assert valid["h_left_mm"].to_list() == [327.0, None, None]
    assert valid["h_right_mm"].to_list() == [327.5, 327.5, None]
    assert rej.select("row", "column", "reason").rows() == [
        (5, "odometer_m", "odometer_m is empty (not allowed here)")]


def test_extra_column_warning_and_optional_columns_as_nulls(tmp_path):
    rows = [r + ",x" for r in _good_rows(3)]
    res, valid, _ = _run(tmp_path, "deflection.csv", "\n".join([HEADER + ",note", *rows]) + "\n")
    assert res.warnings == ("deflection.csv: column note not in the deflection format, ignored",)
    assert valid.columns == DEFLECTION.names
    assert valid["yaw_rate_dps"].null_count() == 3
    assert pq.read_schema(res.valid_path).equals(valid_schema(DEFLECTION), check_metadata=True)
    assert pq.read_schema(res.rejected_path).equals(REJECTED_SCHEMA)


def test_all_rows_rejected_is_still_an_ingest(tmp_path):
    res, valid, rej = _run(tmp_path, "deflection.csv", HEADER + "\n-1,0,20,327,327\nx,0,0,0,0\n")
    assert (res.n_valid, res.n_rejected) == (0, 2)
    assert valid.columns == DEFLECTION.names and rej["row"].to_list() == [2, 3]


def test_gz_equals_csv(tmp_path):
    rows = _good_rows(50)
    rows[10] = rows[10].replace("20.0", "?")
    text = "\n".join([HEADER, *rows]) + "\n"
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = _run(tmp_path / "a", "deflection.csv", text)
    b = _run(tmp_path / "b", "deflection.csv.gz", text)
    assert a[1].equals(b[1])
    assert a[2].drop("file").equals(b[2].drop("file"))
    assert (a[0].n_rows_in, a[0].n_valid, a[0].n_rejected) == (50, 49, 1)


def test_quoted_fields_crlf_and_bom(tmp_path):
    text = ("\ufeffmilepost_start,milepost_end,kind,name\r\n"
            '1.0,1.1,switch,"SW-1, north"\r\n'
            "1.2,1.3,tunnel,T-1\r\n"
            "1.4,1.5, bridge ,BR-2\r\n")
    res, valid, rej = _run(tmp_path, "features.csv", text, table=FEATURES)
    assert valid.select("kind", "name").rows() == [("switch", "SW-1, north"), ("bridge", "BR-2")]
    assert rej.select("row", "column", "reason").rows() == [
        (3, "kind", "kind 'tunnel' is not one of switch, road_crossing, bridge, curve, other")]


# ------------------------------------------------------------------------------ batches


def _reference(lines: list[str], table) -> tuple[list[int], dict[int, str]]:
    """Plain-Python oracle: valid line numbers and {line: first bad column or ''}.

    The monotonic column, as docs/ingest.md states it: among the rows that pass every other
    check (candidates), a glitch is a row that at least two, and more than half, of the
    candidates among the 16 lines after it are not later than, or of the 16 lines before it
    not earlier than; a candidate that is no glitch is valid iff it is later than the last
    valid row."""
    header = lines[0].split(",")
    mono = MONOTONIC.get(table.name, ())
    rejected: dict[int, str] = {}
    cand: dict[int, float] = {}  # line -> value of the monotonic column
    for ln, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        if len(fields) != len(header):
            rejected[ln] = ""
            continue
        row = dict(zip(header, fields, strict=True))
        bad = None
        values = {}
        for col in table.columns:
            if col.name not in row:
                continue
            text = row[col.name].strip()
            if text == "":
                if not col.nullable:
                    bad = bad or col.name
                continue
            try:
                v = float(text)
            except ValueError:
                v = math.nan
            if not math.isfinite(v) or (col.min is not None and v < col.min) or (
                    col.max is not None and v > col.max):
                bad = bad or col.name
            values[col.name] = v
        if bad is not None:
            rejected[ln] = bad
        elif mono and mono[0] in values:
            cand[ln] = values[mono[0]]
    valid, last = [], -math.inf
    for ln in range(2, len(lines) + 1):
        if ln in rejected:
            continue
        if ln not in cand:
            valid.append(ln)
            continue
        v = cand[ln]
        after = [cand[k] for k in range(ln + 1, ln + 17) if k in cand]
        before = [cand[k] for k in range(ln - 16, ln) if k in cand]
        n_after, n_before = sum(w <= v for w in after), sum(w >= v for w in before)
        if (n_after >= 2 and 2 * n_after > len(after)) or (
                n_before >= 2 and 2 * n_before > len(before)) or v <= last:
            rejected[ln] = mono[0]
        else:
            valid.append(ln)
            last = v
    return valid, rejected


@pytest.mark.parametrize("batch_rows", [7, 1_000_000])
@pytest.mark.parametrize("fast", [True, False])
def test_multi_batch_matches_reference(tmp_path, monkeypatch, batch_rows, fast):
    monkeypatch.setattr(ingest, "FAST", fast)
    rng = np.random.default_rng(7)
    rows = _good_rows(300)
    for i in rng.choice(300, 40, replace=False):
        kind = i % 5
        t = float(rows[i].split(",")[0])
        if kind == 0:  # backwards in time by up to 5 rows (crosses batch boundaries of 7),
            # or a glitch far ahead or behind
            dt = rng.choice([-0.01 * rng.integers(1, 6), 50.0, -t])
            rows[i] = f"{t + dt:.2f}" + rows[i][rows[i].index(","):]
        elif kind == 1:
            rows[i] = rows[i].replace("20.0", "2O.0")
        elif kind == 2:
            rows[i] = rows[i] + ",1"
        elif kind == 3:
            rows[i] = rows[i].replace("327.5", "")  # a dropout: valid
        else:
            rows[i] = rows[i].replace("20.0", "-1")
    lines = [HEADER, *rows]
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join(lines) + "\n",
                           batch_rows=batch_rows)
    want_valid, want_rej = _reference(lines, DEFLECTION)
    got = dict(zip(rej["row"].to_list(), rej["column"].fill_null("").to_list(), strict=True))
    assert got == want_rej
    t_want = [float(lines[ln - 1].split(",")[0]) for ln in want_valid]
    assert valid["t_s"].to_list() == pytest.approx(t_want, abs=0)
    assert res.n_rows_in == 300 and res.n_valid == len(want_valid)


def test_chunks_cross_lines_and_carry_time(tmp_path):
    """batch_rows=1 with lines of different lengths: every chunk holds one line."""
    rows = ["0.5,0,20,327,327", "0.25,0,20,327,327", "0.75,0,20,,", "0.7,1,2,3,4"]
    res, valid, rej = _run(tmp_path, "deflection.csv", "\n".join([HEADER, *rows]),
                           batch_rows=1)  # and no newline at the end
    assert rej["row"].to_list() == [3, 5]
    assert rej["reason"][1] == ("t_s 0.7 is not after 0.75 on line 4, the previous valid row "
                                "(time going backwards)")
    assert valid["t_s"].to_list() == [0.5, 0.75]


def test_sparse_problems_fast_equals_exact(tmp_path, monkeypatch):
    """A few problems among many rows (the typed path re-reads only those lines)."""
    rows = _good_rows(400)
    rows[17] = rows[17].replace("327.5", "")  # dropout: valid
    rows[60] = rows[60].replace("327.5", "327.25 ")  # trailing space: polars' typed parse
    rows[61] = rows[61].replace("20.0", "x")  # fails, the text path takes it: valid
    rows[150] = ",".join(rows[150].split(",")[:2])  # short line
    rows[200] = ""  # blank line
    rows[300] = "0.5" + rows[300][4:]  # backwards, a clean row otherwise
    body = "\n".join([HEADER, *rows]) + "\n"
    out = []
    for fast in (True, False):
        monkeypatch.setattr(ingest, "FAST", fast)
        (tmp_path / str(fast)).mkdir()
        res, valid, rej = _run(tmp_path / str(fast), "deflection.csv", body)
        out.append((valid, rej.drop("file")))
    assert out[0][0].equals(out[1][0]) and out[0][1].equals(out[1][1])
    valid, rej = out[0]
    assert rej.select("row", "column").rows() == [(63, "speed_mps"), (152, None), (202, None),
                                                  (302, "t_s")]
    assert valid.height == 396
    assert valid.filter(pl.col("t_s") == 0.60)["h_right_mm"].to_list() == [327.25]
    assert valid.filter(pl.col("t_s") == 0.17)["h_right_mm"].to_list() == [None]


@pytest.mark.parametrize("name", ["features.csv", "features.csv.gz"])
def test_line_longer_than_a_chunk(tmp_path, name):
    long_name = "x" * 300_000  # several probe reads and read() calls
    text = ("milepost_start,milepost_end,kind,name\n1.0,1.1,switch,a\n"
            f"1.2,1.3,bridge,{long_name}\n1.4,1.5,curve,c")
    res, valid, rej = _run(tmp_path, name, text, table=FEATURES, batch_rows=1)
    assert valid["name"].to_list() == ["a", long_name, "c"] and rej.height == 0


@pytest.mark.parametrize("text", ["1e5", ".5", "5.", "+5", "-0", " 1.5", "1.5 ", "1E-3",
                                  "00012", "1_0", "0x1", "inf", "-inf", "NaN", "1e400", "1,5"])
def test_fast_and_exact_paths_agree_on_odd_numbers(tmp_path, monkeypatch, text):
    body = f"{HEADER}\n0,{text},20,327,327\n"  # odometer_m: a number, no bounds
    out = []
    for fast in (True, False):
        monkeypatch.setattr(ingest, "FAST", fast)
        (tmp_path / str(fast)).mkdir()
        _, valid, rej = _run(tmp_path / str(fast), "deflection.csv", body)
        out.append((valid.rows(), rej.drop("file").rows()))
    assert out[0] == out[1]
    try:  # Python's float() also takes "1_0"; a CSV number has no digit separators
        expect = math.nan if "_" in text else float(text.strip())
    except ValueError:
        expect = math.nan
    if text != "1,5":
        assert out[0][0] == ([(0.0, expect, 20.0, 327.0, 327.0, None, None, None)]
                             if math.isfinite(expect) else [])


# ------------------------------------------------------------------------------ example


def test_external_example_ingests_without_rejects(example_dir, tmp_path):
    tables = {"deflection": DEFLECTION, "tags": TAGS, "geometry": GEOMETRY,
              "features": FEATURES, "wheel_loads": WHEEL_LOADS}
    files = sorted(p for p in example_dir.rglob("*.csv*"))
    assert len(files) == 8
    for i, path in enumerate(files):
        rel = str(path.relative_to(example_dir))
        stem = path.name.split(".")[0]
        res = ingest_csv(path, tables[stem], tmp_path / f"v{i}.parquet",
                         tmp_path / f"r{i}.parquet", display_name=rel)
        raw = path.read_bytes()
        n_lines = (gzip.decompress(raw) if path.suffix == ".gz" else raw).count(b"\n") - 1
        assert (res.n_rows_in, res.n_rejected, res.n_valid) == (n_lines, 0, n_lines), rel
        assert res.warnings == ()
        want = pl.read_csv(path)
        got = pl.read_parquet(res.valid_path).select(want.columns)
        assert got.equals(want.cast(got.schema)), rel  # same values as polars reads them
