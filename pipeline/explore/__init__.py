"""``trackstiff explore``: one published survey as an interactive HTML page that opens offline.

Zoom and pan by milepost over linked panels (KE per rail; a pass's measured and modelled h
and the residual against the noise floor; the leading wheels' loads, constant against
measured stiffness; features, anomalies and the diagnosis's intervals). The data is a zoom
pyramid of min/max envelopes (:mod:`pipeline.explore.data`), drawn by BokehJS inline
(:mod:`pipeline.explore.page`). docs/explore.md.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from pipeline import fsio
from pipeline.errors import TrackstiffError


def build_explorer(warehouse: str | Path, survey_id: str, *,
                   progress: Callable[[str], None] | None = None,
                   budget_bytes: int | None = None, max_bins: int | None = None) -> str:
    """The explorer page (HTML text) of a published ``survey_id``. An unpublished survey
    raises TrackstiffError (one line naming it); ``budget_bytes`` caps the inline data (int16,
    before base64; default ``data.DATA_BUDGET_BYTES``): a longer survey gets coarser finest
    bins, not a bigger file. ``max_bins``: bins drawn per view at most (default
    ``data.MAX_BINS``; the bench's naive page draws every finest bin)."""
    from pipeline.explore import data as xd
    from pipeline.explore.page import render
    from pipeline.warehouse import connect_readonly

    warehouse = Path(warehouse)
    con = connect_readonly(warehouse)
    try:
        ids = [r[0] for r in con.sql("select survey_id from surveys order by 1").fetchall()]
        if survey_id not in ids:
            raise TrackstiffError(f"survey {survey_id!r} is not in the warehouse {warehouse} "
                                  f"(published: {', '.join(ids[:8]) or 'none'})")
        data = xd.read(con, warehouse, survey_id, progress=progress,
                       budget_bytes=budget_bytes or xd.DATA_BUDGET_BYTES)
    finally:
        con.close()
    return render(data, title=f"trackstiff explorer: {survey_id}",
                  max_bins=max_bins or xd.MAX_BINS)


def write_explorer(text: str, path: str | Path) -> Path:
    """Write the page atomically (temp file + rename)."""
    return fsio.write_page(text, path)
