"""The planners' linear programs, solved by HiGHS: interior point first, and dual simplex
where the interior point gives up.

HiGHS's interior point is 3–5× faster than its simplex on the planners' dense LPs, but on
badly conditioned ones (the robust move of a slow, lightly damped axis with a second-order
velocity loop, after rounds of added rows) it stops with "numerical difficulties". Taken as
"infeasible", that made feasibility non-monotone in the move length, and the length search
then found moves up to 2.5× longer than needed (143–176 steps where 68–71 are feasible).
"""

from __future__ import annotations

import numpy as np
import scipy.optimize
import scipy.sparse

INTERIOR_POINT_GAVE_UP = (1, 4)
"""``linprog`` statuses after which the dual simplex decides instead: the iteration limit and
numerical difficulties (0 is solved, 2 infeasible)."""


def solve_lp(cost: np.ndarray, a_ub: np.ndarray, b_ub: np.ndarray, a_eq: np.ndarray,
             b_eq: np.ndarray, bounds: list[tuple[float | None, float | None]]
             ) -> scipy.optimize.OptimizeResult:
    """``min cost·x`` subject to ``a_ub x ≤ b_ub``, ``a_eq x = b_eq`` and the bounds.

    :return: ``linprog``'s result: ``status`` 0 with ``x`` when solved, anything else when
        there is no solution.
    """
    problem = {"A_ub": scipy.sparse.csr_matrix(a_ub), "b_ub": b_ub,
               "A_eq": scipy.sparse.csr_matrix(a_eq), "b_eq": b_eq, "bounds": bounds}
    result = scipy.optimize.linprog(cost, method="highs-ipm", **problem)
    if result.status in INTERIOR_POINT_GAVE_UP:
        result = scipy.optimize.linprog(cost, method="highs-ds", **problem)
    return result
