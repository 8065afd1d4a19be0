"""Schemas are the single source: docs, Parquet schemas and views derive from them."""

from __future__ import annotations

import duckdb
import polars as pl
import pytest

from schemas.__main__ import DOC, render
from schemas.raw import DEFLECTION
from schemas.warehouse import STIFFNESS, WAREHOUSE_TABLES


def test_docs_are_generated_from_the_definitions():
    assert DOC.read_text() == render(), "run `python -m schemas` to regenerate docs/schemas.md"


def test_arrow_schema_keeps_not_null_and_units():
    schema = STIFFNESS.arrow_schema()
    assert not schema.field("milepost").nullable
    assert schema.field("KE_kN_per_mm").nullable
    assert schema.field("KE_kN_per_mm").metadata[b"unit"] == b"kN/mm"


def test_every_column_with_a_unit_says_it_in_its_name_or_unit():
    for table in WAREHOUSE_TABLES.values():
        for col in table.columns:
            unit_column = "unit" in table.names and col.name in (
                "value", "threshold", "measured", "predicted", "residual")  # unit per row
            if col.dtype.startswith("f") and col.name != "geometry_corr" and not unit_column:
                assert col.unit, f"{table.name}.{col.name} has no unit"


def test_view_over_files_has_schema_columns_in_order(tmp_path):
    df = pl.DataFrame({"survey_id": ["S"], "line_id": ["L"], "rail": ["L"], "sample": [0],
                       "milepost": [1.0], "chainage_m": [0.0], "t_s": [0.0], "speed_mps": [1.0],
                       "h_mm": [None], "yr_mm": [None], "P_kN": [159.0], "u_MPa": [None],
                       "KE_kN_per_mm": [None], "inversion": ["winkler"], "model_run_id": ["r"],
                       "quality": ["dropout"]})
    path = tmp_path / "s.parquet"
    STIFFNESS.conform(df).write_parquet(path)
    con = duckdb.connect()
    con.execute(STIFFNESS.view_sql("stiffness", [str(path)]))
    assert con.sql("select * from stiffness").columns == STIFFNESS.names


def test_check_expressions_flag_out_of_range_rows():
    df = pl.DataFrame({"speed_mps": [10.0, -1.0, 150.0, None]})
    failures = {reason: df.select(expr).to_series().to_list()
                for reason, expr in DEFLECTION["speed_mps"].check_exprs()}
    assert failures["is below 0 m/s"] == [False, True, False, None]
    assert failures["is above 100 m/s"] == [False, False, True, None]
    assert failures["is empty (not allowed here)"] == [False, False, False, True]


def test_conform_rejects_missing_required_column():
    with pytest.raises(KeyError):
        STIFFNESS.conform(pl.DataFrame({"survey_id": ["S"]}))
