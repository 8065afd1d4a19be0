"""Anomalies: flagged stretches of track from the stiffness and the simulated wheel loads
(``pipeline.anomalies``, thresholds in ``pipeline/thresholds.toml``), into
``derived/anomalies.parquet``."""

from __future__ import annotations

import polars as pl

from pipeline.steps.context import StepContext
from pipeline.steps.options import model_run_id
from pipeline.steps.workdir import new_file, write_json
from schemas import warehouse as wh


def run(ctx: StepContext) -> dict:
    """Flag soft track and transitions (the per-sample stiffness streamed in slices) and load
    anomalies (each simulated batch pair, constant and measured, together): memory stays flat
    with survey length."""
    from pipeline.anomalies import load_anomalies, load_thresholds, stiffness_anomalies

    folder, work = ctx.folder, ctx.work
    inv = ctx.summary("invert")
    thresholds = load_thresholds()
    feat_path = work / "aligned" / "features.parquet"
    features = pl.read_parquet(feat_path) if feat_path.exists() else None
    binned = pl.read_parquet(work / "derived" / "stiffness_10m.parquet",  # what soft track needs
                             columns=["survey_id", "line_id", "rail", "milepost_start",
                                      "u_MPa", "yr_mm", "quality"])
    parts = [stiffness_anomalies(work / "derived" / "stiffness.parquet", features, thresholds,
                                 model_run_id=inv["model_run_id"], binned=binned)]
    del binned
    sim_id = model_run_id(folder.config.survey_id, inv["key"], "sim")
    loads = work / "derived" / "wheel_loads"
    for measured in sorted(loads.glob("measured-*.parquet")):
        pair = [measured, loads / measured.name.replace("measured", "constant")]
        parts.append(load_anomalies([p for p in pair if p.exists()], features, thresholds,
                                    model_run_id=sim_id))
    found = wh.ANOMALIES.conform(pl.concat(parts)).sort("milepost_start")
    with new_file(work / "derived" / "anomalies.parquet") as tmp:
        found.write_parquet(tmp)
    summary = {"counts": dict(found.group_by("kind").len().iter_rows())}
    write_json(work / "anomalies.json", summary)
    return summary
