"""Input faults of docs/input-faults.md on a small synthetic survey: each detected and reported in
one line naming the file (line, column), the rest of the survey processed as if clean.

The CSV-level faults (a t_s glitch, garbage lines, quoted newlines, CR-only files) are in
tests/test_ingest.py; here the faults that need the whole survey: the odometer, survey.toml,
the geometry run, the validation run, and what the command line shows.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipeline import chain
from pipeline.errors import SurveyError, system_problem
from pipeline.odometer import OdometerCheck
from pipeline.survey import open_survey
from pipeline.synth import synth_survey
from trackstiff.cli import main

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """1.5 km (about 6,000 deflection rows), a pass and a 500 Hz validation run."""
    return synth_survey(tmp_path_factory.mktemp("base"), km=1.5, seed=11, validation=True,
                        survey_id="IF")


def _copy(base: Path, dst: Path) -> Path:
    shutil.copytree(base, dst / base.name)
    return dst / base.name


def _edit_column(path: Path, column: str, fn, lines: range | None = None) -> None:
    """``fn(value)`` for ``column`` on the given file lines (header = 1; default all)."""
    text = path.read_text().split("\n")
    col = text[0].split(",").index(column)
    for k in lines or range(2, len(text) + 1):
        if k - 1 < len(text) and text[k - 1]:
            f = text[k - 1].split(",")
            f[col] = repr(fn(float(f[col])))
            text[k - 1] = ",".join(f)
    path.write_text("\n".join(text))


def _align(folder: Path, work: Path) -> dict:
    chain.ingest_step(folder, work)
    return chain.align_step(folder, work)


@pytest.fixture(scope="module")
def clean(base, tmp_path_factory) -> tuple[dict, pl.DataFrame]:
    work = tmp_path_factory.mktemp("clean")
    res = _align(base, work)
    return res, pl.read_parquet(work / "aligned" / "deflection.parquet",
                                columns=["t_s", "milepost"])


def _same_mileposts(work: Path, clean_mp: pl.DataFrame) -> int:
    got = pl.read_parquet(work / "aligned" / "deflection.parquet", columns=["t_s", "milepost"])
    j = got.join(clean_mp, on="t_s", suffix="_clean")
    assert j.height == got.height
    np.testing.assert_allclose(j["milepost"], j["milepost_clean"], rtol=0, atol=1e-9)
    return got.height


# ------------------------------------------------------------------------------ odometer


@pytest.mark.parametrize(("lines", "fn", "what"), [
    (range(2001, 2401), lambda v: v - 150.0, "lines 2001-2400"),  # -150 m on 400 rows
    (range(4001, 4002), lambda v: v + 5000.0, "line 4001"),  # +5000 m on one row
    (range(4001, 4002), lambda v: 1e15, "line 4001"),  # crashed after a minute
])
def test_odometer_jumps_are_quarantined_and_the_rest_placed_as_if_clean(base, clean, tmp_path,
                                                                        lines, fn, what):
    folder = _copy(base, tmp_path)
    _edit_column(folder / "deflection.csv", "odometer_m", fn, lines)
    res = _align(folder, tmp_path / "work")
    n = len(lines)
    assert res["n_samples"] == clean[0]["n_samples"] - n
    assert res["warnings"] == [f"deflection.csv: odometer faults, {n} row{'s' * (n > 1)} "
                               f"quarantined ({what}): see the rejected view"]
    assert any("odometer faults" in note for note in res["notes"])  # the alignment note
    rej = pl.read_parquet(tmp_path / "work" / "rejected" / "_odometer.parquet")
    assert rej["row"].to_list() == list(lines)
    assert set(rej["column"]) == {"odometer_m"} and set(rej["file"]) == {"deflection.csv"}
    assert rej["reason"][0].startswith(f"odometer_m jumps {'-150.0' if n > 1 else '+'}")
    assert json.loads(rej["raw"][0])["t_s"]  # the row's values are kept
    assert _same_mileposts(tmp_path / "work", clean[1]) == res["n_samples"]
    assert res["geometry"]["quality"] == clean[0]["geometry"]["quality"]  # as if clean


def test_an_odometer_counting_backwards_is_refused_in_one_line(base, tmp_path):
    folder = _copy(base, tmp_path)
    path = folder / "deflection.csv"
    odo = pl.read_csv(path)["odometer_m"]
    _edit_column(path, "odometer_m", lambda v: round(odo[0] + odo[-1] - v, 4))
    with pytest.raises(SurveyError) as info:
        _align(folder, tmp_path / "work")
    msg = str(info.value)
    steps = f"{odo.len() - 1:,}"
    assert msg.startswith(f"{path}, line 3, column odometer_m: odometer_m disagrees with "
                          f"speed_mps x time on {steps} of {steps} steps")
    assert msg.endswith("it cannot place this run") and "\n" not in msg


def test_odometer_check_is_the_same_in_any_batches():
    """Streamed a batch at a time: the same stretches however the log is cut."""
    n, dt = 5000, 0.0147
    t = np.arange(n) * dt
    v = 17.0 + np.sin(np.arange(n) / 700.0)
    odo = np.r_[0.0, np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)] + 1000.0
    odo[1200:1260] = odo[1200] - (odo[1200:1260] - odo[1200])  # a stretch counting backwards
    odo[3000] += 80.0  # a spike
    odo[4000:] -= 700.0  # a reset to the end of the run: the shorter side goes
    lines = np.arange(2, n + 2)
    out = []
    for batch in (n, 997, 1):
        c = OdometerCheck("d.csv")
        for i in range(0, n, batch):
            c.feed(t[i:i + batch], odo[i:i + batch], v[i:i + batch], lines[i:i + batch])
        out.append([(s.first, s.last, s.reason) for s in c.result()])
    assert out[0] == out[1] == out[2]
    spans = [(a, b) for a, b, _ in out[0]]
    assert spans[0][0] in (1201, 1202) and spans[0][1] == 1259
    assert spans[1:] == [(3000, 3000), (4000, n - 1)]
    assert "runs backwards" in out[0][0][2] and "jumps -700.0 m at line 4002" in out[0][2][2]


# ------------------------------------------------------------------------------ survey.toml


@pytest.mark.parametrize(("old", "new", "says"), [
    ("H_mm = 330.0", "H_mm = nan", "[sensor] H_mm = nan is not a finite number"),
    ("E_GPa = 207.0", "E_GPa = inf", "[rail] E_GPa = inf is not a finite number"),
    ("nominal_wheel_kN = 159.0", "nominal_wheel_kN = 1e308",
     "[load] nominal_wheel_kN = 1e+308 is outside 1 to 1000"),
    ("noise_mm = 0.15", 'noise_mm = "0.15"', "[sensor] noise_mm = '0.15' must be a number"),
])
def test_survey_toml_numbers_must_be_finite_and_plausible(base, tmp_path, old, new, says):
    folder = _copy(base, tmp_path)
    toml = folder / "survey.toml"
    toml.write_text(toml.read_text().replace(old, new))
    with pytest.raises(SurveyError) as info:
        open_survey(folder)
    assert str(info.value) == f"{toml}: {says}"


def test_survey_toml_not_utf8_is_one_line_and_nightly_goes_on(base, tmp_path):
    from flows.nightly import scan_inbox

    inbox = tmp_path / "inbox"
    bad, good = inbox / "a", inbox / "b"
    for folder in (bad, good):
        shutil.copytree(base, folder)
    toml = bad / "survey.toml"
    toml.write_bytes(b"# capteur r\xe9gl\xe9\n" + toml.read_bytes())
    with pytest.raises(SurveyError) as info:
        open_survey(bad)
    assert str(info.value) == (f"{toml}, line 1: not UTF-8 text (byte 0xe9); save it as UTF-8")
    items = scan_inbox(inbox, tmp_path / "wh")
    assert [(i.folder, i.status) for i in items] == [(bad, "error"), (good, "new")]
    assert items[0].message == str(info.value)


# ------------------------------------------------------------------------------ geometry


def test_geometry_that_does_not_overlap_is_not_used_and_says_so(base, tmp_path):
    folder = _copy(base, tmp_path)
    _edit_column(folder / "geometry" / "geometry.csv", "milepost", lambda v: v + 100.0)
    res = _align(folder, tmp_path / "work")
    geo = res["geometry"]
    assert (geo["quality"], geo["offset_m"], geo["used"]) == ("none", None, False)
    assert geo["note"].endswith("they do not overlap, geometry not used")
    assert res["warnings"] == [f"geometry/geometry.csv: {geo['note']}"]
    assert not (tmp_path / "work" / "aligned" / "geometry.parquet").exists()
    assert not (tmp_path / "work" / "aligned" / "features.parquet").exists()
    options = chain.ChainOptions(effects=("rail_profile",))
    with pytest.raises(SurveyError, match="needs a geometry run .* that overlaps"):
        chain.invert_step(folder, tmp_path / "work", options)


# ------------------------------------------------------------------------------ validation


def _wheel_loads(folder: Path) -> Path:
    return next((folder / "validation").glob("*/wheel_loads.csv"))


def test_a_validation_run_below_500_hz_is_not_compared_and_says_so(base, tmp_path):
    folder = _copy(base, tmp_path)
    path = _wheel_loads(folder)
    lines = path.read_text().split("\n")
    path.write_text("\n".join([lines[0], *lines[1::5]]))  # every 5th row: 100 Hz
    work = tmp_path / "work"
    res = _align(folder, work)
    (prefix, problems), = res["not_compared"].items()
    assert prefix == "validation/IF-V1"
    assert problems == ["validation/IF-V1/wheel_loads.csv: sampled at 100 Hz; the format needs "
                        "500 Hz or more"]
    assert res["warnings"] == [f"{problems[0]}: run not compared"]
    # the rest of the survey is processed: the pass is compared, the validation run is not
    options = chain.ChainOptions()
    chain.invert_step(folder, work, options)
    chain.simulate_step(folder, work, options)
    cmp = chain.compare_step(folder, work, options)
    assert f"{problems[0]}: run not compared" in cmp["notes"]
    sources = set(pl.read_parquet(work / "derived" / "residuals.parquet")["source"])
    assert sources == {"passes/IF-P1"}


def test_a_validation_clock_off_by_a_quarter_is_caught_by_its_odometer_and_tags(base, tmp_path):
    folder = _copy(base, tmp_path)
    _edit_column(_wheel_loads(folder), "t_s", lambda v: round(v * 1.25, 6))
    problems = _align(folder, tmp_path / "work")["not_compared"]["validation/IF-V1"]
    assert any("its clock disagrees with its odometer" in p and "x1.250" in p for p in problems)
    assert any(p.startswith("validation/IF-V1/tags.csv: the tags' times do not fit") for p in
               problems)


def test_a_clean_survey_has_no_warnings(clean):
    assert clean[0]["warnings"] == [] and clean[0]["not_compared"] == {}
    assert clean[0]["geometry"]["used"] and clean[0]["geometry"]["quality"] in ("good", "fair")


# ------------------------------------------------------------------------------ the command line


def test_file_system_errors_are_one_line_with_the_exit_status_they_deserve():
    ro = system_problem(OSError(errno.EROFS, "Read-only file system", "/w/manifest.json"))
    assert (str(ro), ro.exit_code) == ("/w/manifest.json: Read-only file system", 2)
    full = system_problem(OSError(errno.ENOSPC, "No space left on device", "/w/x.parquet"))
    assert (str(full), full.exit_code) == ("/w/x.parquet: No space left on device", 1)
    duck = system_problem(RuntimeError('IO Error: Cannot open file "/w/trackstiff.duckdb": '
                                       "Read-only file system\nmore"))
    assert duck.exit_code == 2 and "\n" not in str(duck)
    assert system_problem(ValueError("a bug")) is None  # a bug keeps its traceback


def test_a_read_only_warehouse_is_one_line_before_any_work(base, tmp_path, monkeypatch, capsys):
    import tempfile

    def refuse(*a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(tmp_path / "wh"))

    monkeypatch.setattr(tempfile, "TemporaryFile", refuse)
    assert main(["run", str(base), "--warehouse", str(tmp_path / "wh")]) == 2
    assert capsys.readouterr().err == f"trackstiff: {tmp_path / 'wh'}: Read-only file system\n"


@pytest.mark.usefixtures("prefect_harness")
def test_input_mistakes_exit_2_in_one_line_without_prefect_lines(base, tmp_path):
    """In a fresh process as a user runs it (Prefect's console lines would show there): a
    fault found inside the flow (the odometer, in align) and one found before it."""
    from prefect.settings import PREFECT_API_URL

    folder = _copy(base, tmp_path)
    path = folder / "deflection.csv"
    odo = pl.read_csv(path)["odometer_m"]
    _edit_column(path, "odometer_m", lambda v: round(odo[0] + odo[-1] - v, 4))
    env = {**os.environ, "PREFECT_API_URL": str(PREFECT_API_URL.value()),
           "PYTHONPATH": str(REPO)}
    env.pop("PREFECT_LOGGING_HANDLERS_CONSOLE_LEVEL", None)

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "trackstiff.cli", *args], env=env,
                              capture_output=True, text=True, timeout=600)

    p = run("run", str(folder), "--warehouse", str(tmp_path / "wh"))
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and p.stderr.startswith(f"trackstiff: {path}, line 3, "
                                                             "column odometer_m: ")
    toml = folder / "survey.toml"
    toml.write_text(toml.read_text().replace("H_mm = 330.0", "H_mm = nan"))
    p = run("run", str(folder), "--warehouse", str(tmp_path / "wh"))
    assert (p.returncode, p.stderr) == (2, f"trackstiff: {toml}: [sensor] H_mm = nan is not a "
                                           "finite number\n")
