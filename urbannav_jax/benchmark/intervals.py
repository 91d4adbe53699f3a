"""Mean and 95% Student-t interval over seeds. NumPy only (no SciPy).

The half-width is ``t(0.975, n - 1) * s / sqrt(n)`` with ``s`` the sample standard deviation
(``ddof=1``); ``t`` comes from a table for 1..30 degrees of freedom and from the Cornish-Fisher
expansion around the normal quantile beyond (error < 1e-4 at 31 dof, shrinking as 1/dof^4).
One seed has no spread to measure: its half-width is NaN (a gap), never 0. NaN values (a
missing score) are left out before counting.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from urbannav_jax.tables import Estimate

Z_975 = 1.959963984540054  # the normal distribution's 0.975 quantile
# t(0.975, dof) for dof = 1..30 (to 7 digits; standard tables).
T_975 = (12.7062047, 4.3026527, 3.1824463, 2.7764451, 2.5705818, 2.4469119, 2.3646243, 2.3060041,
         2.2621572, 2.2281389, 2.2009852, 2.1788128, 2.1603687, 2.1447867, 2.1314495, 2.1199053,
         2.1098155, 2.1009220, 2.0930241, 2.0859634, 2.0796138, 2.0738731, 2.0686576, 2.0638986,
         2.0595386, 2.0555294, 2.0518305, 2.0484071, 2.0452296, 2.0422725)


def t_975(dof: float) -> float:
    """The 0.975 quantile of Student's t with ``dof`` degrees of freedom (``inf``: the normal's)."""
    if not dof >= 1:
        raise ValueError(f"t_975: dof={dof!r}, expected >= 1")
    if math.isinf(dof):
        return Z_975
    if dof <= len(T_975) and float(dof).is_integer():
        return T_975[int(dof) - 1]
    z, v = Z_975, float(dof)
    return (z + (z**3 + z) / (4 * v) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * v**2)
            + (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / (384 * v**3))


def estimate(values: Sequence[float]) -> Estimate:
    """Mean and 95% half-width of per-seed values; NaN mean for no values, NaN half-width for one."""
    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return Estimate(math.nan, math.nan)
    if n == 1:
        return Estimate(float(x[0]), math.nan)
    return Estimate(float(x.mean()), float(t_975(n - 1) * x.std(ddof=1) / math.sqrt(n)))


def bounds(e: Estimate) -> tuple[float, float]:
    """(low, high) of the interval; NaN, NaN without one."""
    return e.mean - e.half_width, e.mean + e.half_width


def overlap(a: Estimate, b: Estimate) -> bool | None:
    """Whether two intervals overlap; None when either has none."""
    if math.isnan(a.half_width) or math.isnan(b.half_width):
        return None
    (a0, a1), (b0, b1) = bounds(a), bounds(b)
    return a0 <= b1 and b0 <= a1
