"""Identification error table of ``identify_second_order`` over a zeta x omega_n grid.

Each record is an independent simulation (``scipy.signal.lsim`` of the continuous
``omega_n^2 / ((s^2 + 2 zeta omega_n s + omega_n^2)(tau s + 1))``), a 15 um step sampled at
``--sample-rate`` with Gaussian sensor noise of ``--noise`` of the step, 1.5x the 2 % settling
time long (at least 0.1 s). Prints omega_n, zeta and tau errors in %, or the ModelError::

    python tools/identify_grid.py [--tau-ms 0.4] [--noise 0.002] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import scipy.signal as sg

from piezo_hil.errors import ModelError
from piezo_hil.numerics.dynamics import identify_second_order

ZETAS = (0.005, 0.02, 0.1, 0.4, 0.6, 0.8)
OMEGAS = (500.0, 3000.0, 20000.0)
STEP = 15.0


def record(omega_n, zeta, tau, fs, noise, seed, length_factor=1.5):
    """Time (s) and noisy output of a simulated step, ``length_factor`` x the settling time."""
    settle = max(math.log(50) / (zeta * omega_n), math.log(50) * tau)
    n = int(max(0.1, length_factor * settle) * fs)
    t = np.arange(n) / fs
    den = np.polymul([tau, 1.0], [1.0, 2 * zeta * omega_n, omega_n**2])
    _, y, _ = sg.lsim(sg.lti([STEP * omega_n**2], den), np.ones(n), t)
    return t, y + np.random.default_rng(seed).normal(0.0, noise * STEP, n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tau-ms", type=float, default=0.4)
    ap.add_argument("--noise", type=float, default=0.002)
    ap.add_argument("--sample-rate", type=float, default=20_000.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    tau = args.tau_ms * 1e-3
    print(f"tau = {args.tau_ms} ms, noise {100 * args.noise:g} % of the step, {args.sample_rate:g} Hz")
    print("| zeta | omega_n rad/s | omega_n err % | zeta err % | tau err % | residual/noise | s |")
    print("|---|---|---|---|---|---|---|")
    for z in ZETAS:
        for w in OMEGAS:
            t, y = record(w, z, tau, args.sample_rate, args.noise, args.seed)
            t1 = time.perf_counter()
            try:
                f = identify_second_order(t, y)
                tau_err = f"{100 * (f.tau_s / tau - 1):+.2f}" if tau else f"{f.tau_s * 1e6:.2g} us"
                cells = (f"{100 * (f.omega_n / w - 1):+.3f}", f"{100 * (f.zeta / z - 1):+.2f}", tau_err,
                         f"{f.residual_rms / (args.noise * STEP):.3f}")
            except ModelError as err:
                cells = (f"ModelError: {err}", "", "", "")
            print(f"| {z} | {w:g} | " + " | ".join(cells) + f" | {time.perf_counter() - t1:.2f} |")


if __name__ == "__main__":
    main()
