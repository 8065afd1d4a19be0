"""Report material (matplotlib, no Prefect): the seed paper's figures from a survey's tables
(``figures``) and the per-survey HTML page of ``trackstiff report`` (``build``: steps reading
the warehouse; ``sections``: pure section builders; ``html``: page building blocks). See
docs/report.md."""

from pipeline.report.build import STEPS, ReportOptions, build_report, write_report
from pipeline.report.figures import (
    CASE_STYLE,
    SPEED_50MPH_MPS,
    CubicContact,
    closest_switch_pair,
    fig_road_crossing,
    fig_stiffness_curves,
    fig_switch_close,
    fig_switch_pair,
    fig_wheel_load,
    peak_increments,
    plain_track_increments,
    ride,
    ride_tracks,
    stiffness_curves,
    track_frame,
    write_png,
)

__all__ = [
    "STEPS",
    "ReportOptions",
    "build_report",
    "write_report",
    "CASE_STYLE",
    "SPEED_50MPH_MPS",
    "CubicContact",
    "closest_switch_pair",
    "fig_road_crossing",
    "fig_stiffness_curves",
    "fig_switch_close",
    "fig_switch_pair",
    "fig_wheel_load",
    "peak_increments",
    "plain_track_increments",
    "ride",
    "ride_tracks",
    "stiffness_curves",
    "track_frame",
    "write_png",
]
