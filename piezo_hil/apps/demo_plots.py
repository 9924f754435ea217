"""The demo's figures, in the layout of the paper's Fig. 9, 11 and 12 (matplotlib, PNG)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_plots"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_plots(out_dir: Path, ident: dict, tracking: list[dict], steps: list[dict], harmonic: dict) -> list[Path]:
    """Write ``fig09_hysteresis.png``, ``fig11_steps.png``, ``fig12_harmonic.png`` into ``out_dir``.

    Returns
    -------
    list of Path
        The files written.
    """
    plt = _pyplot()
    paths = []

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    axes[0].plot(ident["u_sine"], ident["y_sine"], lw=0.8)
    axes[0].set(title="identification: 40 V, 1 Hz (uncompensated)", xlabel="U (V)", ylabel="deflection (um)")
    for ax, label in zip(axes[1:], ("uncompensated", "compensated")):
        for row in tracking:
            if row["frequency_hz"] != 1.0:
                continue
            ref, _, y = row["traces"][label]
            half = slice(len(ref) // 2, None)
            ax.plot(ref[half], y[half], lw=0.8, label=f"{row['amplitude_um']:g} um, 1 Hz")
        ax.plot([-15, 15], [-15, 15], "k:", lw=0.6)
        ax.set(title=f"reference vs deflection, {label}", xlabel="reference (um)", ylabel="deflection (um)")
        ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig09_hysteresis.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 5))
    for s in steps:
        if s["shaper"] not in ("none", "zv", "zvd", "zvdd"):
            continue
        t, y = s["trace"]
        ax.plot(t * 1e3, y, lw=0.9, label=f"{s['shaper']} ({s['impulses']} impulses): "
                f"{s['overshoot_percent']:.1f} %, {s['settling_time_ms']:.1f} ms")
    ax.set(title="15 um step responses (Fig. 11)", xlabel="time (ms)", ylabel="deflection (um)", xlim=(-2, 60))
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "fig11_steps.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, (am, ap) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    f = np.asarray(harmonic["frequency_hz"])
    for name, resp in harmonic.items():
        if name == "frequency_hz":
            continue
        am.semilogx(f, resp["magnitude_db"], label=name)
        ap.semilogx(f, np.degrees(np.unwrap(np.radians(resp["phase_deg"]))), label=name)
    am.set(title="harmonic response, reference -> deflection (Fig. 12)", ylabel="magnitude (dB)")
    ap.set(xlabel="frequency (Hz)", ylabel="phase (deg, unwrapped)")
    am.legend()
    am.grid(True, which="both", lw=0.3)
    ap.grid(True, which="both", lw=0.3)
    fig.tight_layout()
    paths.append(out_dir / "fig12_harmonic.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths
