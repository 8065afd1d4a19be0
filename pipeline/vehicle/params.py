"""Vehicle parameters under physics.md's public names, SI units."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import SurveyError

G_MPS2 = 9.81
MAX_PARAM = 1e10  # SI; the largest parameter (a pad stiffness, N/m) is about 2e8


@dataclass(frozen=True)
class VehicleParams:
    """A four-axle car with three-piece trucks. Defaults: the built-in ``hopper286k``.

    Masses kg, inertias kg m^2, lengths m, stiffness N/m, damping N s/m.
    """

    name: str = "hopper286k"
    m_c: float = 122000.0  # car body with bolsters and lading
    J_theta: float = 2.6e6  # car body pitch inertia
    J_phi: float = 2.3e5  # car body roll inertia
    l_c: float = 6.1  # half the truck centre distance
    b_s: float = 0.99  # half the lateral spacing of the spring nests
    m_f: float = 500.0  # side frame
    J_f: float = 200.0  # side frame pitch inertia
    axle_spacing_m: float = 1.778  # truck wheelbase
    m_w: float = 680.0  # half wheelset with bearing and adapter
    k_s: float = 4.7e6  # spring nest, per side
    c_s: float = 4.0e4
    k_p: float = 2.0e8  # bearing adapter pad, per wheel
    c_p: float = 2.0e4
    c_t: float = 6.0e4  # track damping under each wheel

    @property
    def static_wheel_load_N(self) -> float:
        """Static load per wheel (N) on level track: total mass g / 8."""
        return (self.m_c + 4 * self.m_f + 8 * self.m_w) * G_MPS2 / 8.0

    def with_wheel_load(self, wheel_kN: float) -> VehicleParams:
        """The same car with the body mass (and inertias) scaled to give ``wheel_kN`` (kN)."""
        m_c = wheel_kN * 1e3 * 8.0 / G_MPS2 - 4 * self.m_f - 8 * self.m_w
        if m_c <= 0:
            raise ValueError(f"wheel load {wheel_kN} kN is below the unsprung weight")
        s = m_c / self.m_c
        return dataclasses.replace(self, m_c=m_c, J_theta=self.J_theta * s, J_phi=self.J_phi * s)


PARAM_NAMES = tuple(f.name for f in dataclasses.fields(VehicleParams) if f.name != "name")


def hopper286k() -> VehicleParams:
    """The built-in loaded 286,000 lb coal hopper of physics.md (159 kN static wheel load)."""
    return VehicleParams()


def read_vehicle_toml(path: str | Path | None) -> VehicleParams:
    """A vehicle.toml (inputs.md): any missing parameter takes the hopper286k value."""
    if path is None:
        return hopper286k()
    from pipeline.survey import read_toml

    path = Path(path)
    d = read_toml(path)
    values = {}
    for key, value in d.items():
        if key == "name":
            values["name"] = str(value)
            continue
        if key not in PARAM_NAMES:
            continue  # extra keys are ignored (inputs.md), reported by the caller if wanted
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not 0 <= value <= MAX_PARAM:  # nan and inf fail too
            raise SurveyError(path, f"{key} = {value!r} must be a number from 0 to "
                              f"{MAX_PARAM:g}")
        values[key] = float(value)
    values.setdefault("name", path.parent.name if path.parent.name else "vehicle")
    return dataclasses.replace(hopper286k(), **values)
