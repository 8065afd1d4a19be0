"""Anomaly tables: flagged stretches of track from stiffness and simulated wheel loads.

Six kinds (schemas.warehouse.ANOMALIES), one module each, thresholds and their sources in
``pipeline/thresholds.toml`` (one section a kind):

* ``soft_track``: 100 m running mean of the modulus ``u`` (per rail) at most 14 MPa.
* ``short_soft_spot``: a 20-100 m stretch whose 20 m mean of ``u`` is at most 0.4 of the
  running median of ``u`` over the 400 m around it.
* ``stiffness_transition``: the median KE over 6 m on one side of a point is at least 1.5 times
  the median over 6 m on the other side.
* ``high_dynamic_load``: ``Q >= Q_static + 90 kN`` (measured-stiffness run).
* ``wheel_unloading``: ``Q <= 0.10 Q_static`` (measured-stiffness run).
* ``hidden_by_standard_analysis``: the measured-stiffness run's peak load exceeds the
  constant-stiffness run's at the same milepost by more than 10 % of static.

Every detector works the same way, vectorised (``stretches``): a per-sample flag and a
"badness" (larger is worse), run-length grouping of consecutive flagged samples per rail (and
wheel) into stretches, then stretches of both rails and all wheels that overlap or lie closer
than ``merge_gap`` merged into one row (rail ``both`` when both rails take part). A row's
``value`` and ``threshold`` are those of its worst sample. Each row names the nearest geometry
feature (``features.nearest_feature``). See docs/anomalies.md.

Two routes give the same rows (``routes``): ``stiffness_anomalies`` and ``load_anomalies``
stream and work with numpy per series; ``stiffness_anomalies_polars`` and
``load_anomalies_polars`` are the whole-frame polars reference. A new kind is one module
(``thresholds`` says what it declares) and its section in thresholds.toml.
"""

from pipeline.anomalies.features import KIND_PRIORITY, feature_label, nearest_feature
from pipeline.anomalies.reading import CHUNK_ROWS, Source
from pipeline.anomalies.routes import (
    load_anomalies,
    load_anomalies_polars,
    stiffness_anomalies,
    stiffness_anomalies_polars,
)
from pipeline.anomalies.scoring import SCORED_KINDS, score_anomalies, truth_features
from pipeline.anomalies.thresholds import (
    DEFAULT_THRESHOLDS,
    FeatureReach,
    Threshold,
    Thresholds,
    kinds,
    load_thresholds,
)

__all__ = [
    "CHUNK_ROWS",
    "DEFAULT_THRESHOLDS",
    "KIND_PRIORITY",
    "SCORED_KINDS",
    "FeatureReach",
    "Source",
    "Threshold",
    "Thresholds",
    "feature_label",
    "kinds",
    "load_anomalies",
    "load_anomalies_polars",
    "load_thresholds",
    "nearest_feature",
    "score_anomalies",
    "stiffness_anomalies",
    "stiffness_anomalies_polars",
    "truth_features",
]
