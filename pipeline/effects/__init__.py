"""Physical effects, picked by name: ``make_effects(["rail_profile", "void:g_mm=2"])``."""

from pipeline.effects.registry import (
    Effect,
    Param,
    available,
    make_effects,
    parse_spec,
    register,
    split_specs,
)

__all__ = ["Effect", "Param", "available", "make_effects", "parse_spec", "register", "split_specs"]
