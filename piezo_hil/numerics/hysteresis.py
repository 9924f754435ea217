"""Prandtl-Ishlinskii (PI) static hysteresis: model, analytic inverse, identification.

The PI model (paper eq. 2) is a weighted sum of backlash (play) operators,

    z_i[k] = max(u[k] - r_i, min(u[k] + r_i, z_i[k-1])),     y[k] = sum_i h_i z_i[k],

with thresholds ``0 = r_0 < r_1 < ... < r_{n-1}`` (so ``z_0 = u`` and ``h_0`` is the linear
part) and weights ``h_i``. Its inverse is again a PI model (eq. 3-4, with the sign of ``h'_0``
corrected, see ``paper/NOTES.md``); it exists when ``h_0 > 0`` and every partial sum
``S_i = h_0 + ... + h_i > 0``. The inverse is exact only from matched states:
:meth:`PIModel.inverse_state` maps a direct state to the inverse's.

The model acts on the drive ``u`` directly (no centring), so the all-zero state is the
actuator at rest at 0 V. Identification therefore assumes the recorded sweep starts from
that rest state (e.g. the daemon's bipolar +-40 V sine from 0 V, or a unipolar sweep from
0 V); thresholds are spread over the drive's half-range (``r_i = A (i / n)^p``, denser near 0
where the small moves after a reversal live; :func:`pi_thresholds`) so every operator moves on
both branches of the loop, whether the drive is bipolar or unipolar.

The model is in :mod:`piezo_hil.numerics.pi_model`; identification and the loop measurement
in :mod:`piezo_hil.numerics.pi_identify`; every name is importable from here.

Identification (:func:`identify_pi`, or :func:`fit_pi` for the residuals and an optional
output offset) is a bounded linear least-squares fit that keeps the inverse in existence.
:func:`hysteresis_percent` measures a loop the way the paper reports it (18.6 % at 1 Hz).

Units: ``u`` in V and ``y`` in um for the direct model (swapped for its inverse); the
functions themselves are unit-agnostic.
"""

from __future__ import annotations

from piezo_hil.numerics.pi_identify import PIFit, fit_pi, hysteresis_percent, identify_pi, pi_thresholds
from piezo_hil.numerics.pi_model import DEFAULT_N_OPERATORS, PIModel, play_operators

__all__ = [
    "PIModel",
    "PIFit",
    "play_operators",
    "identify_pi",
    "fit_pi",
    "hysteresis_percent",
    "pi_thresholds",
    "DEFAULT_N_OPERATORS",
]
