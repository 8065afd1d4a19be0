"""Inversion contracts beyond the tabulated loads (issue 14: a clamp at 20-400 kN survived).

docs/inversion.md: outside ``P_range_kN`` the table is extended linearly in ln P, not held at
its edge column. On the cubic foundation yr/P depends on P, so a held column inverts a 16 kN
or a 440 kN wheel as if it were 20 or 400 kN: 15-24 % off in u (measured). The linear
extension is measured at 1.2 % (16 kN) and 0.4 % (440 kN); 3 % leaves room for the table.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stiffness import cubic
from pipeline.stiffness.invert import CubicInversion

EI = 207e9 * 3.95e-5  # 136RE rail, N m^2
D = 1.22  # sensor distance, m
A = 1.778  # axle spacing, m


@pytest.mark.parametrize("P_kN", [16.0, 440.0])
def test_loads_outside_the_table_are_extrapolated_not_clamped(P_kN):
    inv = CubicInversion(EI, D, A).fit()
    u = np.geomspace(2.0, 150.0, 12)
    yr = cubic.two_wheel(u, P_kN, EI, D, A)[0]
    res = inv.predict(yr, P_kN)
    np.testing.assert_allclose(res.u_MPa, u, rtol=0.03)
    assert np.all(res.quality == 0)
