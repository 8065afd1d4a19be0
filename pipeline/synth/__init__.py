"""``trackstiff synth``'s library: synthetic survey folders (inputs.md) with their truth.

The truth is computed by the direct route only (closed forms, scipy BVP and
finite-difference solves, the vehicle model integrated by scipy's DOP853); this package never
imports ``pipeline.stiffness`` (the fitted inversion tables it is used to test),
``pipeline.vehicle.integrate`` (the fast vehicle integrator), ``pipeline.vehicle.laws`` or
``pipeline.effects``. See docs/synth.md.
"""

from pipeline.synth.generate import default_survey_id, synth_survey
from pipeline.synth.hidden import ALL_EFFECTS, HIDDEN_EFFECTS, OUTSIDE_EFFECTS, parse_hidden
from pipeline.synth.loads import wheel_load_history

__all__ = ["ALL_EFFECTS", "HIDDEN_EFFECTS", "OUTSIDE_EFFECTS", "default_survey_id",
           "parse_hidden", "synth_survey", "wheel_load_history"]
