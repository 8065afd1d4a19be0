"""``trackstiff explore``: one offline HTML page per published survey, tried in a real browser.

A 3 km synthetic survey (an extra pass, the vehicle simulation) is published into a fresh
warehouse; a diagnosis summary with located intervals and unexplained stretches is put in its
work folder, as ``trackstiff diagnose`` leaves one. The page is made through the CLI and opened
in Debian's chromium (Playwright), with every request that would leave the file refused:

- it loads without a console error, a page error or a network request;
- a mouse-wheel zoom over a panel narrows the visible milepost range, and every panel
  follows; "go to milepost" moves there and draws the finest bins;
- what the panels draw at that zoom is the warehouse's own numbers (KE per bin equal to the
  mean of the ``stiffness`` view over the bin, min <= mean <= max);
- a screenshot is taken;
- the pyramid's reductions and the int16 quantisation are exact on closed forms.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from browser import browser, open_offline, two_frames  # tests/browser.py
from PIL import Image

from pipeline import chain
from pipeline.explore import data as xd
from pipeline.survey import M_PER_MI, content_sha256
from pipeline.synth import synth_survey
from pipeline.warehouse import connect_readonly
from trackstiff.cli import main

SID = "EXPLORE-3K"


@pytest.fixture(scope="module")
def published(tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("explore")
    folder = synth_survey(tmp / "in", km=3.0, seed=15, survey_id=SID)
    wh = tmp / "wh"
    key = chain.processing_key(content_sha256(folder), chain.ChainOptions())
    work = wh.resolve() / "_work" / SID / key[:16]
    chain.SurveyChain().run(folder, work, wh)
    con = connect_readonly(wh)
    lo, hi = con.sql("select min(milepost), max(milepost) from stiffness").fetchall()[0]
    con.close()
    summary = {  # what the diagnosis leaves in the work folder (only the parts read here)
        "rows": [{"effect": "void", "verdict": "missing",
                  "params": json.dumps({"g_mm": 1.2, "intervals": [[lo + 0.30, lo + 0.302]]})}],
        "unexplained": [{"milepost_start": lo + 0.8, "milepost_end": lo + 0.9,
                         "source": "passes/EXPLORE-3K-P1"}],
        "noise_floor": [{"source": f"passes/{SID}-P1", "channel": "h_left", "unit": "mm",
                         "noise_floor": 0.19}],
    }
    (work / "diagnosis.json").write_text(json.dumps(summary))
    out = tmp / "explore.html"
    assert main(["explore", SID, "--warehouse", str(wh), "-o", str(out), "--quiet"]) == 0
    return {"wh": wh, "html": out, "lo": lo, "hi": hi, "tmp": tmp}


def test_page_is_one_file_with_everything_inline(published):
    """No element loads anything (the browser test below refuses every request, too)."""
    from html.parser import HTMLParser

    refs = []

    class Refs(HTMLParser):
        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            refs.extend(f"{tag} {k}={a[k]}" for k in ("src", "href") if a.get(k))
            if tag in ("link", "iframe", "object", "embed", "base"):
                refs.append(tag)

    text = published["html"].read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    Refs().feed(text)
    assert refs == []
    for lane in ("features", "diagnosis: located", "diagnosis: unexplained"):
        assert lane in text
    assert published["html"].stat().st_size < 30e6


def test_in_chromium_it_loads_offline_and_zooms_by_milepost(published):
    lo, hi = published["lo"], published["hi"]
    with browser() as b:
        page, problems = open_offline(b, published["html"])
        page.goto(published["html"].as_uri())
        page.wait_for_function("window.TS_READY === true", timeout=60_000)
        two_frames(page)
        full = page.evaluate("window.TS_VIEW")
        assert full["start"] == pytest.approx(lo, abs=1e-6)
        assert full["end"] >= hi - 1e-6
        # a real wheel zoom over the stiffness panel (the second canvas: after the overview)
        canvas = page.locator(".bk-Canvas").nth(1)
        box = canvas.bounding_box()
        page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)
        for _ in range(4):
            page.mouse.wheel(0, -400)
            two_frames(page)
        zoomed = page.evaluate("window.TS_VIEW")
        assert zoomed["end"] - zoomed["start"] < 0.8 * (full["end"] - full["start"])
        assert full["start"] <= zoomed["start"] < zoomed["end"] <= full["end"]
        # go to a milepost range: the finest level, 1 m bins on a 3 km survey
        a, z = lo + 0.5, lo + 0.6
        page.fill("#ts-goto input[name=mp]", f"{a:.4f}-{z:.4f}")
        page.click("#ts-goto button")
        page.wait_for_function(f"Math.abs(window.TS_VIEW.start - {a:.4f}) < 1e-3")
        two_frames(page)
        view = page.evaluate("window.TS_VIEW")
        assert view["level"] == 0 and view["bin_m"] == pytest.approx(1.0)
        assert "mileposts" in page.inner_text("#ts-status")
        drawn = page.evaluate("""() => {
            const s = Bokeh.documents[0].get_model_by_name('bins').data, D = window.TS_D;
            return {x: Array.from(s.x), mean: Array.from(s.ke_L_mean),
                    min: Array.from(s.ke_L_min), max: Array.from(s.ke_L_max),
                    x0: D.x0, w: D.levels[0].w};
        }""")
        shot = published["tmp"] / "explore.png"
        page.screenshot(path=str(shot), full_page=True)
        assert problems == {"console": [], "pageerror": [], "network": []}
    with Image.open(shot) as img:
        assert img.width >= 1200 and img.height >= 900
    _drawn_bins_are_the_warehouse_means(published["wh"], drawn, a, z)


def _drawn_bins_are_the_warehouse_means(wh, drawn: dict, a: float, z: float) -> None:
    x = np.array(drawn["x"])
    inside = (x > a) & (x < z)
    assert inside.sum() >= 100  # ~160 one-metre bins in 0.1 mi
    bins = np.floor((x[inside] - drawn["x0"]) / drawn["w"]).astype(int)
    con = connect_readonly(wh)
    rows = dict(con.sql(
        "select cast(floor((milepost - $1) / $2) as bigint) as b, avg(KE_kN_per_mm) "
        "from stiffness where survey_id = $3 and rail = 'L' and quality = 'ok' group by 1",
        params=[drawn["x0"], drawn["w"], SID]).fetchall())
    con.close()
    want = np.array([rows.get(int(b), np.nan) for b in bins])
    got = np.array(drawn["mean"])[inside]
    ok = np.isfinite(want)
    assert ok.sum() >= 90
    np.testing.assert_allclose(got[ok], want[ok], atol=0.02)  # int16 quantum: ~0.005 kN/mm
    lo, hi = np.array(drawn["min"])[inside][ok], np.array(drawn["max"])[inside][ok]
    assert np.all(lo <= got[ok] + 0.02) and np.all(got[ok] <= hi + 0.02)


def test_intervals_floors_and_notes_are_read(published):
    con = connect_readonly(published["wh"])
    try:
        data = xd.read(con, published["wh"], SID)
    finally:
        con.close()
    lanes = {r["lane"] for r in data.intervals}
    assert {"features", "diagnosis: located", "diagnosis: unexplained"} <= lanes
    located = [r for r in data.intervals if r["lane"] == "diagnosis: located"]
    assert located[0]["end"] - located[0]["start"] == pytest.approx(0.002)
    assert data.floors == {"L": 0.19} and "diagnosis" in data.floor_note
    assert data.h_source == f"passes/{SID}-P1" and data.loads_run is not None
    assert data.w0_m == 1.0


def test_lanes_merge_near_intervals_when_zoomed_out():
    rows = [{"lane": "anomalies L", "start": 1.0, "end": 1.001, "label": "soft_track (high): x",
             "colour": xd.SEVERITY_COLOUR["high"]},
            {"lane": "anomalies L", "start": 1.003, "end": 1.004, "label": "soft_track (low): y",
             "colour": xd.SEVERITY_COLOUR["low"]},
            {"lane": "features", "start": 2.0, "end": 2.0, "label": "switch S1",
             "colour": "#1f77b4"}]
    fine, coarse = xd.lane_levels(rows, [0.0001, 0.01])
    assert len(fine["start"]) == 3 and fine["label"][1] == "soft_track (high): x"
    switch = fine["label"].index("switch S1")
    assert fine["end"][switch] - fine["start"][switch] == pytest.approx(0.0001)  # one bin wide
    merged = coarse["lane"].index("anomalies L")
    assert len(coarse["start"]) == 2
    assert coarse["colour"][merged] == xd.SEVERITY_COLOUR["high"]  # the worst member's
    assert coarse["label"][merged].startswith("2 intervals")
    assert coarse["length_m"][merged] == pytest.approx(0.004 * M_PER_MI)


def test_diagnosis_without_intervals_or_with_odd_ones_is_tolerated():
    assert xd.diagnosis_intervals(None, []) == []
    odd = {"unexplained": [{"milepost_start": "x"}, [1.0]], "unexplained_structure": {
        "passes/P": {"worst_stretches": [{"milepost_start": 2.0, "milepost_end": 1.9}]}},
        "rows": [{"effect": "void", "params": "not json"}]}
    out = xd.diagnosis_intervals(odd, [])
    assert [(r["start"], r["end"]) for r in out] == [(1.9, 2.0)]


def test_diagnosis_lanes_from_located_voids_and_described_structure():
    """diagnosis.json as `trackstiff diagnose` writes it: the void search's intervals under
    ``located`` and each structured source's worst stretches under ``where``."""
    summary = {"located": {"void": {"intervals": [
                   {"milepost_start": 10.0, "milepost_end": 10.002, "rail": "L"},
                   {"milepost_start": 11.0, "milepost_end": 11.003, "hint": True}],
                   "strongest_left": {"z": 7.1, "milepost": 12.0}}},
               "unexplained": [{"source": "passes/P1", "where": [
                   {"milepost_start": 13.0, "milepost_end": 13.5},
                   {"milepost_start": 14.0, "milepost_end": 14.1}]}],
               "unexplained_structure": {"passes/P1": {"where": []}}}
    rows = [{"effect": "void", "verdict": "missing", "params": "{}"}]
    out = xd.diagnosis_intervals(summary, rows)
    located = [(r["start"], r["label"]) for r in out if r["kind"] == "located"]
    assert located == [(10.0, "void (missing)"), (11.0, "void (missing)")]
    stretches = [(r["start"], r["end"]) for r in out if r["kind"] == "unexplained"]
    assert stretches == [(13.0, 13.5), (14.0, 14.1)]


def test_pyramid_reductions_and_quantisation_on_closed_forms():
    v = np.array([1.0, 5.0, np.nan, 3.0, 2.0, 2.0, 2.0, 2.0, 7.0])
    n = np.array([1, 3, 0, 2, 1, 1, 1, 1, 4])
    assert xd.reduce_level(v, n, "min").tolist()[:2] == [1.0, 2.0]
    assert xd.reduce_level(v, n, "max").tolist() == [5.0, 2.0, 7.0]
    assert xd.reduce_level(v, n, "mean")[0] == pytest.approx((1 + 15 + 6) / 6)
    assert xd.reduce_level(v, n, "rms")[0] == pytest.approx(np.sqrt((1 + 75 + 18) / 6))
    levels = xd.pyramid(v, n, "mean", 3)
    assert [a.size for a in levels] == [9, 3, 1]
    assert levels[2][0] == pytest.approx(np.nansum(v * n) / n[np.isfinite(v)].sum())
    codes, scale, offset = xd.quantise(levels)
    back = offset + scale * codes[0].astype(float)
    ok = np.isfinite(v)
    assert np.abs(back[ok] - v[ok]).max() <= scale / 2 + 1e-12
    assert codes[0][2] == xd.NAN_CODE
    # a 1000 km survey's 32 arrays keep the page under the budget: 10 m finest bins
    assert xd.finest_bin_m(1e6, 32) == 10.0 and xd.finest_bin_m(20e3, 32) == 1.0
    assert xd.n_levels(100_000) == 5 and xd.n_levels(xd.MAX_BINS) == 1
    assert M_PER_MI == pytest.approx(1609.344)
