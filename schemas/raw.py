"""Raw survey files, contract v1 (``docs/inputs.md``).

Bounds are plausibility limits: a value outside them is a corrupt sample, quarantined with
its reason, not a physical extreme that the pipeline should process.
"""

from __future__ import annotations

from schemas import Column, Table

T_S = Column("t_s", unit="s", description="time since start of run, strictly increasing", min=0.0)
ODO = Column("odometer_m", unit="m", description="the car's own distance count (drifts)")
SPEED = Column("speed_mps", unit="m/s", description="car speed (same encoder as odometer)",
               min=0.0, max=100.0)

DEFLECTION = Table(
    "deflection",
    file_stem="deflection",
    description="The deflection car's log: one row per encoder sample, in time order.",
    columns=(
        T_S,
        ODO,
        SPEED,
        Column("h_left_mm", unit="mm", nullable=True, min=0.0, max=2000.0,
               description="sensor to rail head, left rail; empty = dropout"),
        Column("h_right_mm", unit="mm", nullable=True, min=0.0, max=2000.0,
               description="sensor to rail head, right rail; empty = dropout"),
        Column("load_left_kN", unit="kN", required=False, nullable=True, min=-50.0, max=1000.0,
               description="optional: measured vertical load on the left measuring wheel"),
        Column("load_right_kN", unit="kN", required=False, nullable=True, min=-50.0, max=1000.0,
               description="optional: measured vertical load on the right measuring wheel"),
        Column("yaw_rate_dps", unit="deg/s", required=False, nullable=True, min=-90.0, max=90.0,
               description="optional: car-body yaw rate; curvature = yaw rate / speed"),
    ),
)

TAGS = Table(
    "tags",
    file_stem="tags",
    description="Wayside location tags passed by a run (axle 1 of the logging car).",
    columns=(
        Column("t_s", unit="s", description="time the tag was passed, run clock", min=0.0),
        Column("odometer_m", unit="m", description="odometer reading at the tag"),
        Column("milepost", unit="mi", description="surveyed milepost of the tag"),
        Column("tag_id", dtype="str", description="wayside tag id"),
    ),
)

GEOMETRY = Table(
    "geometry",
    file_stem="geometry",
    description="Track geometry car run, one row per foot, mileposts tag-corrected.",
    columns=(
        Column("milepost", unit="mi", description="geometry-car milepost"),
        Column("profile_left_mm", unit="mm", nullable=True, min=-500.0, max=500.0,
               description="unloaded-rail vertical space curve, left, positive up"),
        Column("profile_right_mm", unit="mm", nullable=True, min=-500.0, max=500.0,
               description="unloaded-rail vertical space curve, right, positive up"),
        Column("crosslevel_mm", unit="mm", nullable=True, min=-500.0, max=500.0,
               description="left minus right rail height"),
        Column("gage_mm", unit="mm", nullable=True, min=1000.0, max=2000.0, description="gage"),
        Column("curvature_deg", unit="deg/100ft", nullable=True, min=-60.0, max=60.0,
               description="signed degree of curve, positive for curves to the right"),
    ),
)

FEATURES = Table(
    "features",
    file_stem="features",
    description="Geometry features (switches, crossings, bridges, curves) by milepost extent.",
    columns=(
        Column("milepost_start", unit="mi", description="start of the feature"),
        Column("milepost_end", unit="mi", description="end of the feature"),
        Column("kind", dtype="str",
               allowed=("switch", "road_crossing", "bridge", "curve", "other"),
               description="switch | road_crossing | bridge | curve | other"),
        Column("name", dtype="str", nullable=True, description="free text"),
    ),
)

WHEEL_LOAD_COLUMNS = tuple(f"Q_{axle}{side}_kN" for axle in range(1, 5) for side in "LR")

WHEEL_LOADS = Table(
    "wheel_loads_measured",
    file_stem="wheel_loads",
    description="Instrumented-car vertical wheel/rail forces, 500 Hz or more.",
    columns=(T_S, ODO, SPEED)
    + tuple(
        Column(name, unit="kN", nullable=True, min=-100.0, max=2000.0,
               description=f"measured vertical force, wheel {name[2:4]}")
        for name in WHEEL_LOAD_COLUMNS
    ),
)

RAW_TABLES = {t.name: t for t in (DEFLECTION, TAGS, GEOMETRY, FEATURES, WHEEL_LOADS)}

# Columns whose values must increase from row to row (else the row is quarantined).
MONOTONIC = {"deflection": ("t_s",), "wheel_loads_measured": ("t_s",), "tags": ("t_s",)}
