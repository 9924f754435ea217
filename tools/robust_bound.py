"""The shortest 2 % settling any shaper can reach on the lagged linear part, by linear programming.

    python tools/robust_bound.py [--lag-ms 0.395] [--signed]

Over the plants ``D(s) / (tau s + 1)`` with omega_n 3092 rad/s x0.9/1/1.1, zeta 0.029 x0.5/1/2 and
tau x0.9/1.1: the smallest settling time T such that impulses on a 1/32-period grid up to T keep
every step response under 1 % overshoot and within 2 % from T on (impulses within [0, 0.5] of
the step; ``--signed``: within [-0.5, 0.5] with the staircase between 0 and 1.14 of the step,
about 45 V for a 40 V step). A lower bound for the issue's target on the full chain, whose
linear part this is.
"""

from __future__ import annotations

import argparse
import math

import numpy as np
from scipy.optimize import linprog

from piezo_hil.numerics.dynamics import lagged_step


def feasible(n: int, plants, signed: bool, per: int = 32) -> bool:
    dt = 2 * math.pi / per
    tk = np.arange(n + 1) * dt
    t_s = n * dt
    tj = np.arange(dt / 2, t_s + 2 * math.pi / 0.9 + 4 * max(p[2] for p in plants), dt / 2)
    m = np.stack([lagged_step(tj[:, None] - tk[None, :], r, z, tau) for r, z, tau in plants]) - 1.0
    up, low = m.reshape(-1, n + 1), -m[:, tj >= t_s, :].reshape(-1, n + 1)
    rows, rhs = [up, low], [np.full(len(up), 0.01), np.full(len(low), 0.02)]
    if signed:
        tri = np.tril(np.ones((n + 1, n + 1)))
        rows += [tri, -tri]
        rhs += [np.full(n + 1, 1.14), np.zeros(n + 1)]
    res = linprog(np.zeros(n + 1), A_ub=np.vstack(rows), b_ub=np.concatenate(rhs), A_eq=np.ones((1, n + 1)),
                  b_eq=[1.0], bounds=[(-0.5 if signed else 0.0, 0.5)] * (n + 1), method="highs")
    return res.status == 0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--lag-ms", type=float, default=0.395)
    p.add_argument("--signed", action="store_true")
    a = p.parse_args()
    wn, zeta, tau = 3092.0, 0.029, a.lag_ms * 1e-3 * 3092.0
    plants = [(r, zeta * zf, tau * lf) for r in (0.9, 1.0, 1.1) for zf in (0.5, 1.0, 2.0) for lf in (0.9, 1.1)]
    lo, hi = 8, 128
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if feasible(mid, plants, a.signed) else (mid, hi)
    print(f"lag {a.lag_ms} ms, {'signed' if a.signed else 'positive'} impulses: shortest worst-case 2 % settling "
          f"with <= 1 % overshoot = {hi * 2 * math.pi / 32 / wn * 1e3:.3f} ms (grid {2 * math.pi / 32 / wn * 1e6:.0f} us)")


if __name__ == "__main__":
    main()
