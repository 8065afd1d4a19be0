"""Hidden effects of ``trackstiff synth``: names, parameters, parsing, drawing."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable

import numpy as np

from pipeline.vehicle.params import VehicleParams

HIDDEN_EFFECTS = ("dynamic_load", "cubic_foundation", "void", "rail_profile", "track_damping",
                  "friction_wedge")

# Where each effect acts in the generator (the dispatch generate.py follows):
#   "basin"      the two-wheel basin that gives yr (deflection.py: cubic_basin, void_basin)
#   "h_term"     an extra term of h (deflection.rail_profile_term_mm)
#   "load"       P is the measuring wheel's actual load, from the reference ride (loads.py)
#   "simulation" the force laws of every car ridden over the truth (the validation run, the
#                actual loads of dynamic_load, the load channels): SIMULATION_LAWS gives the
#                law's spec, loads.ride_laws lays it on the truth track, loads._deriv rides it
ACTS_ON: dict[str, frozenset[str]] = {
    "dynamic_load": frozenset({"load"}),
    "cubic_foundation": frozenset({"basin", "simulation"}),
    "void": frozenset({"basin", "simulation"}),
    "rail_profile": frozenset({"h_term"}),
    "track_damping": frozenset({"simulation"}),
    "friction_wedge": frozenset({"simulation"}),
}
# name -> f(params) -> the spec of the rides' force laws (loads.ride_laws' keys). The void
# intervals come from the truth track (generate.build_track), not from the parameters.
SIMULATION_LAWS: dict[str, Callable[[dict], dict]] = {
    "cubic_foundation": lambda p: {"contact": "cubic", "y_c_mm": p["y_c"]},
    "void": lambda p: {"contact": "void", "alpha": p["alpha"]},
    "track_damping": lambda p: {"c_t0_Ns_per_m": p["c_t0"], "c_t_exponent": p["n"]},
    "friction_wedge": lambda p: {"mu_w": p["mu_w"], "c_s_Ns_per_m": p["c_s"]},
}

_CAR = VehicleParams()  # hopper286k: every car the generator rides is one (c_s, c_t shared)

# name -> {param: (unit, lower bound, upper bound, range drawn from when not given or None)}
# The baseline values: y_c = inf, alpha = 1, n = 0, mu_w = 0 with c_s = the vehicle's.
PARAMS: dict[str, dict[str, tuple]] = {
    "dynamic_load": {},
    "cubic_foundation": {"y_c": ("mm", 0.5, math.inf, (3.0, 8.0))},
    "void": {
        "alpha": ("-", 0.0, 1.0, None),  # default 0.2, not drawn
        "g": ("mm", 0.05, 20.0, None),  # else drawn 0.5-3 mm per interval and rail
        "count": ("-", 1, 100000, None),  # else 3-10 per 10 km
        "length_m": ("m", 0.5, 50.0, None),  # else 2-8 m per interval
    },
    "rail_profile": {},
    # docs/synth.md "Hidden effects" says why these ranges
    "track_damping": {
        "n": ("-", 0.0, 3.0, (0.5, 1.5)),
        "c_t0": ("N s/m", 0.0, 1e6, None),  # default the vehicle's c_t (6e4), not drawn
    },
    "friction_wedge": {
        "mu_w": ("-", 0.0, 0.5, (0.05, 0.15)),
        "c_s": ("N s/m", 0.0, 1e6, (0.0, 0.3 * _CAR.c_s)),  # the wedges replace the damper
    },
}


# The effects catalogue's parameter names (``trackstiff run --effects``) -> the generator's, so
# one spec works in both places: ``cubic_foundation:y_c_mm=4`` is ``y_c = 4`` here.
CATALOGUE_NAMES: dict[str, dict[str, str]] = {
    "cubic_foundation": {"y_c_mm": "y_c"},
    "void": {"g_mm": "g"},
}


def parse_hidden(spec: str) -> tuple[str, dict]:
    """``"EFFECT"``, ``"EFFECT:k=v,k=v"`` (the ``--effects`` syntax) or ``"EFFECT=k=v,k=v"``
    -> ``(effect, {k: float})``, parameter names as in ``PARAMS`` (the catalogue's names of
    ``CATALOGUE_NAMES`` are accepted for them).

    >>> parse_hidden("void=g=1.5,alpha=0.3")
    ('void', {'g': 1.5, 'alpha': 0.3})
    >>> parse_hidden("cubic_foundation:y_c_mm=4")
    ('cubic_foundation', {'y_c': 4.0})
    """
    text = spec.strip()
    cut = min((i for i in (text.find(":"), text.find("=")) if i >= 0), default=len(text))
    name, rest = text[:cut].strip(), text[cut + 1:]
    if name not in HIDDEN_EFFECTS:
        raise ValueError(f"unknown hidden effect {name!r} (one of {', '.join(HIDDEN_EFFECTS)})")
    params: dict = {}
    alias = CATALOGUE_NAMES.get(name, {})
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, eq, value = item.partition("=")
        if not eq:
            raise ValueError(f"hidden effect parameter {item!r} is not key=value")
        key = alias.get(key.strip(), key.strip())
        try:
            params[key] = float(value)
        except ValueError:
            raise ValueError(f"hidden effect parameter {key}={value!r} is not a number"
                             ) from None
    check_params(name, params)
    return name, params


def blind_survey_id(seed: int, km: float, hidden: str | None, params: dict | None) -> str:
    """``SYN-<seed>-<6 hex digits>``: the command line's default survey id. The digits are a
    hash of the case (seed, length, hidden effect and given parameters), so two cases never
    share a folder and a re-run names the same one, but the id does not say which effect is
    hidden (the truth file does): a diagnosis can be tried blind. Not a secret: anyone with
    the code can recompute it."""
    blob = json.dumps([int(seed), float(km), hidden, sorted((params or {}).items())])
    return f"SYN-{int(seed)}-{hashlib.sha256(blob.encode()).hexdigest()[:6]}"


def check_params(name: str, params: dict) -> None:
    """Reject unknown names and values out of bounds (ValueError, one line)."""
    spec = PARAMS[name]
    for key, value in params.items():
        if key not in spec:
            also = {v: k for k, v in CATALOGUE_NAMES.get(name, {}).items()}
            allowed = ", ".join(f"{k} (or {also[k]})" if k in also else k for k in spec) or "none"
            raise ValueError(f"{name} has no parameter {key!r} (allowed: {allowed})")
        unit, lo, hi, _ = spec[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                lo <= value <= hi) or (key == "alpha" and value <= 0):
            raise ValueError(f"{name}: {key} = {value!r} ({unit}) must be in [{lo}, {hi}]")


def resolve_params(name: str | None, given: dict | None, rng: np.random.Generator) -> dict:
    """The effect's parameters: given values, the rest drawn from their ranges (seeded)."""
    if name is None:
        if given:
            raise ValueError("hidden_params given without a hidden effect")
        return {}
    if name not in HIDDEN_EFFECTS:
        raise ValueError(f"unknown hidden effect {name!r} (one of {', '.join(HIDDEN_EFFECTS)})")
    params = dict(given or {})
    check_params(name, params)
    for key, (_, _, _, draw) in PARAMS[name].items():
        if key not in params and draw is not None:
            params[key] = float(rng.uniform(*draw))
    if name == "void":
        params.setdefault("alpha", 0.2)
        if "count" in params:
            params["count"] = int(params["count"])
    if name == "track_damping":
        params.setdefault("c_t0", _CAR.c_t)
    return params


def acts_on(name: str | None, where: str) -> bool:
    """Does hidden effect ``name`` (None: clean) act on ``where`` (see ``ACTS_ON``)?"""
    return name is not None and where in ACTS_ON[name]


def simulation_laws(name: str | None, params: dict) -> dict | None:
    """The spec of the force laws of every car the generator rides over this survey's truth
    (``loads.ride_laws``), or None for the baseline laws."""
    if name is None or name not in SIMULATION_LAWS:
        return None
    return SIMULATION_LAWS[name](params)


def simulation_only(name: str | None) -> bool:
    """Does ``name`` act on the rides only (invisible in h: track_damping, friction_wedge)?"""
    return name is not None and ACTS_ON[name] == frozenset({"simulation"})


def json_params(params: dict) -> dict:
    """``params`` for the truth file: an infinite value (the cubic baseline) as ``"inf"``."""
    return {k: "inf" if isinstance(v, float) and math.isinf(v) else v
            for k, v in params.items()}
