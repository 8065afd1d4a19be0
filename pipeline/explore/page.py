"""The explorer page: Bokeh figures on one shared milepost range, the zoom pyramid inline, and
the few lines of JavaScript that pick a level and slice it on every zoom or pan.

Why Bokeh: its figures draw on a 2D canvas (no WebGL, so a headless or remote browser draws
them too), panels share one ``Range1d`` (zoom one, all follow), ``RangeTool`` gives the
overview's draggable window, ``CustomJS`` runs our slicing on range changes, and
``Resources(mode="inline")`` puts BokehJS itself (1.3 MB) in the file: the page needs no
network, no CDN and no server. (Plotly's bundled JS would do as well but is 4.6 MB and draws
many points in WebGL.) docs/explore.md says more.
"""

from __future__ import annotations

import base64
import html
import json
import warnings

import numpy as np
from bokeh.embed import components
from bokeh.events import DocumentReady
from bokeh.layouts import gridplot
from bokeh.models import (
    BasicTickFormatter,
    ColumnDataSource,
    CustomJS,
    FactorRange,
    HoverTool,
    Range1d,
    RangeTool,
    Span,
)
from bokeh.plotting import figure
from bokeh.resources import Resources

from pipeline.explore.data import (
    FACTOR,
    LANES,
    MAX_BINS,
    RAILS,
    ExploreData,
    lane_levels,
    n_levels,
    pyramid,
    quantise,
)
from pipeline.survey import M_PER_MI

WIDTH_PX = 1200
RAIL_COLOUR = {"L": "#1f77b4", "R": "#9467bd"}
MEASURED_COLOUR = {"L": "#111111", "R": "#666666"}
CASE_COLOUR = {"constant": "#2ca02c", "measured": "#d62728"}
WHEEL_DASH = {"1L": "solid", "1R": "dashed"}
TOOLS = "xpan,xwheel_zoom,xbox_zoom,reset,save"
MIN_VIEW_M = 20.0  # the closest zoom: a few bins of the finest level

JS = r"""
(function () {
  function meta() {
    if (!window.TS_D) window.TS_D = JSON.parse(document.getElementById("ts-meta").textContent);
    return window.TS_D;
  }
  function codes() {  // the int16 pyramid, decoded once (after the first paint, or on demand)
    const D = meta();
    if (D.codes) return D.codes;
    const b64 = document.getElementById("ts-data").textContent.trim();
    let bytes;
    if (Uint8Array.fromBase64) { bytes = Uint8Array.fromBase64(b64); }
    else {
      const s = atob(b64); bytes = new Uint8Array(s.length);
      for (let i = 0; i < s.length; i++) bytes[i] = s.charCodeAt(i);
    }
    D.codes = new Int16Array(bytes.buffer, bytes.byteOffset, bytes.byteLength >> 1);
    return D.codes;
  }
  // The page starts with the coarsest level over the whole survey (from Python): nothing to
  // slice until the first zoom; the pyramid is decoded while the reader looks.
  window.tsReady = function () {
    const D = meta(), src = Bokeh.documents[0].get_model_by_name("bins");
    const top = D.levels[D.levels.length - 1];
    src._ts = {L: D.levels.length - 1, a: D.x0, b: D.x0 + top.n * top.w};
    const lanes = Bokeh.documents[0].get_model_by_name("lanes");
    if (lanes) lanes._L = D.levels.length - 1;
    window.tsUpdate(window.tsRange(), src);
    window.TS_READY_AT = performance.now();
    window.TS_READY = true;
    setTimeout(function () { codes(); window.TS_DECODED = true; }, 0);
  };
  // The finest level with at most max_bins bins in view, sliced to the view and a quarter of a
  // view either side; panning inside that slice costs no slicing.
  window.tsUpdate = function (xr, src) {
    const t0 = performance.now();
    const D = meta();
    const a = xr.start, b = xr.end, span = Math.max(b - a, 1e-12);
    let L = D.levels.length - 1;
    for (let i = 0; i < D.levels.length; i++) {
      if (span / D.levels[i].w <= D.max_bins) { L = i; break; }
    }
    const lanes = Bokeh.documents[0].get_model_by_name("lanes");
    if (lanes && lanes._L !== L) { lanes.data = D.lanes[L]; lanes._L = L; }
    const lev = D.levels[L], c = src._ts;
    if (!(c && c.L === L && a >= c.a && b <= c.b)) {
      const i0 = Math.max(0, Math.floor((a - 0.25 * span - D.x0) / lev.w));
      const i1 = Math.min(lev.n, Math.ceil((b + 0.25 * span - D.x0) / lev.w));
      const n = Math.max(0, i1 - i0), data = {x: new Float64Array(n)};
      for (let k = 0; k < n; k++) data.x[k] = D.x0 + (i0 + k + 0.5) * lev.w;
      for (const [name, col] of Object.entries(D.cols)) {
        const out = new Float64Array(n), base = col.start[L] + i0, all = codes();
        for (let k = 0; k < n; k++) {
          const v = all[base + k];
          out[k] = v === -32768 ? NaN : col.offset + col.scale * v;
        }
        data[name] = out;
      }
      src.data = data;
      src._ts = {L: L, a: D.x0 + i0 * lev.w, b: D.x0 + i1 * lev.w};
      window.TS_SLICE_MS = performance.now() - t0;  // slicing and Bokeh's set_data
    }
    const m = span * D.m_per_mi;
    const len = m >= 2000 ? (m / 1000).toFixed(m >= 20000 ? 0 : 1) + " km" : m.toFixed(0) + " m";
    const bin = lev.w * D.m_per_mi;
    const el = document.getElementById("ts-status");
    const binText = bin >= 1000 ? (bin / 1000).toFixed(2) + " km"
      : bin.toFixed(bin < 10 ? 1 : 0) + " m";
    if (el) el.textContent = "mileposts " + a.toFixed(4) + " to " + b.toFixed(4) + " (" + len +
      "), bins of " + binText + ": the band is each bin's min to max, the line its mean";
    window.TS_VIEW = {start: a, end: b, level: L, bin_m: bin, n: src.data.x.length};
  };
  window.tsToggle = function (names, on) {
    const doc = Bokeh.documents[0];
    for (const n of names) { const r = doc.get_model_by_name(n); if (r) r.visible = on; }
  };
  window.tsRange = function () {
    return Bokeh.documents[0].get_model_by_name("main_x");
  };
  window.tsGoto = function (text) {
    const xr = window.tsRange(), D = meta();
    const nums = (text || "").split(/\s*(?:-|to|,|\s)\s*/).map(Number).filter(Number.isFinite);
    if (!nums.length) return false;
    let a, b;
    if (nums.length >= 2) { a = Math.min(nums[0], nums[1]); b = Math.max(nums[0], nums[1]); }
    else { const h = 0.5 * (xr.end - xr.start); a = nums[0] - h; b = nums[0] + h; }
    a = Math.max(a, D.lo); b = Math.min(b, D.hi);
    if (!(b > a)) return false;
    xr.setv({start: a, end: b});
    return true;
  };
})();
"""

CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; color: #222;
       margin: 0 auto; padding: 0.4em 1em 2em; max-width: 1320px; }
h1 { font-size: 1.35em; margin: 0.3em 0; }
p { margin: 0.3em 0; font-size: 0.92em; }
#ts-status { font-size: 0.88em; color: #333; background: #f3f3ee; padding: 0.25em 0.6em;
             border-left: 3px solid #cc9; margin: 0.4em 0; min-height: 1.2em; }
form { margin: 0.3em 0; font-size: 0.9em; }
.note { color: #666; font-size: 0.88em; }
#ts-legend { font-size: 0.85em; margin: 0.3em 0 0.5em; display: flex; flex-wrap: wrap;
             gap: 0.2em 1.6em; }
#ts-legend label { margin-right: 0.8em; white-space: nowrap; cursor: pointer; }
#ts-legend .sw { display: inline-block; width: 1.6em; margin: 0 0.3em 0.2em 0.1em;
                 vertical-align: middle; }
"""


def _figure(title: str, x_range: Range1d, height: int, y_label: str, **kw) -> figure:
    p = figure(title=title, x_range=x_range, height=height, width=WIDTH_PX, tools=TOOLS,
               active_scroll="xwheel_zoom", output_backend="canvas",
               min_border_left=80, min_border_right=20, **kw)
    p.yaxis.axis_label = y_label
    p.xaxis.formatter = BasicTickFormatter(use_scientific=False)
    p.title.text_font_size = "10pt"
    return p


class Legends:
    """The series of every panel, for the page's own HTML legend above the figures (swatch,
    label and a checkbox that hides the series). Bokeh's legend re-draws a canvas per entry
    on every change of data: a third of a zoom's cost on a 1000 km survey."""

    def __init__(self) -> None:
        self.panels: list[tuple[str, list[dict]]] = []

    def panel(self, name: str) -> list[dict]:
        self.panels.append((name, []))
        return self.panels[-1][1]

    @staticmethod
    def add(entries: list[dict], key: str, label: str, colour: str, renderers: list,
            dash: str = "solid") -> None:
        for i, r in enumerate(renderers):
            r.name = f"{key}/{i}"
        entries.append({"key": key, "label": label, "colour": colour, "dash": dash,
                        "names": [r.name for r in renderers]})

    def html(self) -> str:
        rows = []
        for name, entries in self.panels:
            items = "".join(
                f'<label><input type="checkbox" checked onchange=\'window.tsToggle('
                f'{html.escape(json.dumps(e["names"]))}, this.checked)\'>'
                f'<span class="sw" style="border-top: 3px {e["dash"]} {e["colour"]}"></span>'
                f"{html.escape(e['label'])}</label>" for e in entries)
            if items:
                rows.append(f"<div><b>{html.escape(name)}</b> {items}</div>")
        return f'<div id="ts-legend">{"".join(rows)}</div>'


def _band(p: figure, src: ColumnDataSource, lo: str, hi: str, colour: str, alpha: float = 0.22):
    return p.varea(x="x", y1=lo, y2=hi, source=src, fill_color=colour, fill_alpha=alpha)


def pack(data: ExploreData, max_bins: int = MAX_BINS) -> tuple[dict, bytes]:
    """The pyramid of every column as one int16 buffer and its index (``meta``)."""
    k = n_levels(data.n0, max_bins)
    levels, n, w = [], data.n0, data.w0_mi
    for _ in range(k):
        levels.append({"x0": data.mp0, "w": w, "n": n})
        n, w = -(-n // FACTOR), w * FACTOR
    cols, parts, offset = {}, [], 0
    for name, values in data.columns.items():
        codes, scale, mid = quantise(pyramid(values, data.counts[name], data.kinds[name], k))
        cols[name] = {"scale": scale, "offset": mid, "start": []}
        for c in codes:
            cols[name]["start"].append(offset)
            parts.append(c)
            offset += c.size
    buf = np.concatenate(parts).astype("<i2").tobytes() if parts else b""
    hi = data.mp0 + data.n0 * data.w0_mi
    meta = {"levels": levels, "cols": cols, "x0": data.mp0, "lo": data.mp0, "hi": hi,
            "max_bins": max_bins, "m_per_mi": M_PER_MI,
            "lanes": lane_levels(data.intervals, [lev["w"] for lev in levels])}
    return meta, buf


def _lane_widths(data: ExploreData, max_bins: int) -> list[float]:
    return [data.w0_mi * FACTOR ** k for k in range(n_levels(data.n0, max_bins))]


def _lanes(data: ExploreData, x_range: Range1d, max_bins: int) -> figure | None:
    """Features, anomalies and the diagnosis's intervals in lanes; the page swaps in the
    intervals of the zoom's level (``data.lane_levels``), starting with the coarsest."""
    rows = data.intervals
    lanes = [lane for lane in LANES if any(r["lane"] == lane for r in rows)]
    if not lanes:
        return None
    src = ColumnDataSource(lane_levels(rows, _lane_widths(data, max_bins)[-1:])[0],
                           name="lanes")
    p = _figure("Features, anomalies (by severity) and the diagnosis's intervals; near ones "
                "merge when zoomed out; hover for details", x_range, 40 + 34 * len(lanes), "",
                y_range=FactorRange(*reversed(lanes)))
    bars = p.hbar(y="lane", left="start", right="end", height=0.6, source=src,
                  fill_color="colour", line_color="colour", fill_alpha=0.6)
    p.add_tools(HoverTool(renderers=[bars], tooltips=[
        ("", "@label"), ("mileposts", "@start{0.0000} to @end{0.0000}"),
        ("length", "@length_m{0.0} m")]))
    p.ygrid.grid_line_color = None
    return p


def layout(data: ExploreData, max_bins: int = MAX_BINS):
    """The Bokeh layout (an overview with a draggable window, then the linked panels), its
    range callback and the page's legend."""
    lo, hi = data.mp0, data.mp0 + data.n0 * data.w0_mi
    x_range = Range1d(lo, hi, bounds=(lo, hi), min_interval=MIN_VIEW_M / M_PER_MI,
                      name="main_x")
    src = ColumnDataSource(_whole_survey(data, max_bins), name="bins")
    panels = []
    cols = data.columns
    legends = Legends()

    p = _figure("Effective stiffness KE under one wheel, per rail", x_range, 230, "KE (kN/mm)")
    items = legends.panel("KE")
    for rail in RAILS:
        if f"ke_{rail}_mean" in cols:
            band = _band(p, src, f"ke_{rail}_min", f"ke_{rail}_max", RAIL_COLOUR[rail])
            line = p.line("x", f"ke_{rail}_mean", source=src, color=RAIL_COLOUR[rail],
                          line_width=1.2)
            legends.add(items, f"ke_{rail}", f"rail {rail}", RAIL_COLOUR[rail], [band, line])
    panels.append(p)

    if data.h_source:
        p = _figure(f"Sensor reading h of {data.h_source}: measured (dark) against the model "
                    "(coloured), bin means", x_range, 210, "h (mm)")
        items = legends.panel("h")
        for rail in RAILS:
            if f"h_{rail}_mean" in cols:
                meas = p.line("x", f"h_{rail}_mean", source=src, color=MEASURED_COLOUR[rail],
                              line_width=1)
                model = p.line("x", f"p_{rail}_mean", source=src, color=RAIL_COLOUR[rail],
                               line_width=1.4)
                legends.add(items, f"h_{rail}", f"measured {rail}", MEASURED_COLOUR[rail],
                            [meas])
                legends.add(items, f"p_{rail}", f"model {rail}", RAIL_COLOUR[rail], [model])
        panels.append(p)
        p = _figure("Residual h measured - model: min/max band, RMS line, dashed ± noise "
                    "floor", x_range, 190, "residual (mm)")
        items = legends.panel("residual")
        for rail in RAILS:
            if f"r_{rail}_rms" in cols:
                band = _band(p, src, f"r_{rail}_min", f"r_{rail}_max", RAIL_COLOUR[rail], 0.18)
                rms = p.line("x", f"r_{rail}_rms", source=src, color=RAIL_COLOUR[rail],
                             line_width=1.3)
                legends.add(items, f"r_{rail}", f"rail {rail}", RAIL_COLOUR[rail], [band, rms])
            floor = data.floors.get(rail)
            if floor:
                for sign in (1, -1):
                    p.add_layout(Span(location=sign * floor, dimension="width",
                                      line_color=RAIL_COLOUR[rail], line_dash="dashed",
                                      line_width=1.2))
        panels.append(p)

    if data.loads_run:
        p = _figure("Simulated wheel loads of the leading axle (25 Hz): constant stiffness "
                    "(standard analysis) against the measured KE(x)", x_range, 230,
                    "Q (kN)")
        items = legends.panel("wheel loads")
        for wheel in ("1L", "1R"):
            for case in ("constant", "measured"):
                key = f"q_{wheel}_{case}"
                if f"{key}_mean" in cols:
                    shown = [] if f"{key}_min" not in cols else [
                        _band(p, src, f"{key}_min", f"{key}_max", CASE_COLOUR[case], 0.15)]
                    shown.append(p.line("x", f"{key}_mean", source=src, color=CASE_COLOUR[case],
                                        line_dash=WHEEL_DASH[wheel], line_width=1.2))
                    legends.add(items, key, f"{wheel} {case}", CASE_COLOUR[case], shown,
                                WHEEL_DASH[wheel])
        panels.append(p)

    lanes = _lanes(data, x_range, max_bins)
    if lanes is not None:
        panels.append(lanes)
    panels[-1].xaxis.axis_label = "milepost (mi)"
    for p in panels[:-1]:  # one milepost axis, at the bottom: every other one costs a zoom the
        p.xaxis.major_label_text_font_size = "0pt"  # measuring of its tick labels
        p.xaxis.major_label_standoff = 0

    overview = figure(height=110, width=WIDTH_PX, x_range=(lo, hi), tools="",
                      toolbar_location=None, min_border_left=80, min_border_right=20,
                      title="Whole survey (KE, rail L): drag the shaded window to pan, its "
                            "edges to zoom")
    coarse = _coarse_line(data)
    overview.line(coarse[0], coarse[1], color=RAIL_COLOUR["L"], line_width=1)
    overview.xaxis.formatter = BasicTickFormatter(use_scientific=False)
    overview.yaxis.visible = False
    overview.title.text_font_size = "9pt"
    tool = RangeTool(x_range=x_range)
    tool.overlay.fill_color = "#ffcc66"
    tool.overlay.fill_alpha = 0.3
    overview.add_tools(tool)

    update = CustomJS(args={"xr": x_range, "src": src}, code="window.tsUpdate(xr, src);")
    x_range.js_on_change("start", update)
    x_range.js_on_change("end", update)
    with warnings.catch_warnings():  # each panel's own wheel zoom is active (the merged
        # toolbar's proxy is not, in BokehJS 3.9); gridplot warns that they differ
        warnings.filterwarnings("ignore", message="found multiple competing values")
        grid = gridplot([[overview]] + [[p] for p in panels], merge_tools=True,
                        toolbar_location="right")
    return grid, legends


def _whole_survey(data: ExploreData, max_bins: int = MAX_BINS) -> dict[str, np.ndarray]:
    """The coarsest level of every column: what the first view shows, so the
    figures have data, and ranges, before the page's script runs."""
    k = n_levels(data.n0, max_bins)
    w = data.w0_mi * FACTOR ** (k - 1)
    out = {name: pyramid(v, data.counts[name], data.kinds[name], k)[-1]
           for name, v in data.columns.items()}
    n = next(iter(out.values())).size if out else 0
    return {"x": (data.mp0 + (np.arange(n) + 0.5) * w), **out}


def _coarse_line(data: ExploreData) -> tuple[list, list]:
    values = data.columns.get("ke_L_mean")
    if values is None:
        return [], []
    k = n_levels(data.n0)
    y = pyramid(values, data.counts["ke_L_mean"], "mean", k)[-1]
    w = data.w0_mi * FACTOR ** (k - 1)
    x = data.mp0 + (np.arange(y.size) + 0.5) * w
    return x.tolist(), [None if not np.isfinite(v) else float(v) for v in y]


def render(data: ExploreData, *, title: str, max_bins: int = MAX_BINS) -> str:
    """The whole HTML document (BokehJS inline, the pyramid inline as base64). ``max_bins``
    per view (a bench sets it to the finest level's size: no decimation)."""
    from bokeh.document import Document

    grid, legends = layout(data, max_bins)
    meta, buf = pack(data, max_bins)
    doc = Document()
    doc.add_root(grid)
    doc.js_on_event(DocumentReady, CustomJS(code="window.tsReady();"))
    script, div = components(grid)
    bokeh_js = Resources(mode="inline", components=["bokeh"]).render_js()
    s = data.survey
    facts = (f"line {html.escape(str(s['line_id']))}, {html.escape(str(s['date']))}, "
             f"{float(s['km']):.1f} km, mileposts {data.mp0:.3f} to "
             f"{data.mp0 + data.n0 * data.w0_mi:.3f} ({html.escape(str(s['direction']))} "
             f"along travel), {html.escape(str(s['inversion']))} inversion")
    notes = "".join(f'<p class="note">{html.escape(n)}</p>' for n in data.notes)
    floor = f'<p class="note">{html.escape(data.floor_note)}</p>' if data.floor_note else ""
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{html.escape(title)}</title><style>{CSS}</style>{bokeh_js}"
        f"<script>{JS}</script></head><body>"
        f"<h1>{html.escape(title)}</h1><p>{facts}.</p>"
        "<p>Mouse wheel over a panel: zoom the mileposts; drag: pan; the magnifier in the "
        "toolbar: zoom to a dragged box; the arrows: back to the whole survey. Every panel "
        "follows. Untick a series above the figures to hide it.</p>"
        '<form id="ts-goto" onsubmit="window.tsGoto(this.elements.mp.value); return false;">'
        '<label>Go to milepost <input name="mp" size="22" placeholder="e.g. 512.3 or '
        '512.3-514"></label> <button type="submit">go</button></form>'
        f'<div id="ts-status"></div>{notes}{floor}{legends.html()}{div}'
        f'<script type="application/json" id="ts-meta">{json.dumps(meta)}</script>'
        f'<script type="application/octet-stream" id="ts-data">'
        f"{base64.b64encode(buf).decode('ascii')}</script>{script}</body></html>\n")
