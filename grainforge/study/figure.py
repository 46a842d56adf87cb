"""A study's curves as a picture: q/p and volumetric strain against axial strain (triaxial), the void ratio
against log stress and the stress against strain (oedometer, isotropic)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .run import StudyResult

__all__ = ["plot_study"]


def plot_study(result: StudyResult, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Draw a study's curves.

    Parameters
    ----------
    result : StudyResult
        The finished test.
    path : path-like
        The PNG written.
    dpi : int
        Its resolution.

    Returns
    -------
    Path
    """
    from ..report.figure import pyplot, save_png

    plt = pyplot()
    c, q, m = result.curve, result.quantities, result.meta
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    if m["test"] == "triaxial":
        shear = np.array([s == "shear" for s in c["stage"]])
        ea = 100 * c["axial_strain"][shear]
        axes[0].plot(ea, c["q"][shear] / c["p"][shear], "k-")
        axes[0].set(xlabel="axial strain (%)", ylabel="q / p", title="stress ratio")
        sphi = np.sin(np.radians(q["friction_angle_peak"]))
        axes[0].axhline(
            6 * sphi / (3 - sphi), color="tab:red", ls=":", lw=1, label=f"peak {q['friction_angle_peak']:.1f} deg"
        )
        scs = np.sin(np.radians(q["friction_angle_critical"]))
        axes[0].axhline(
            6 * scs / (3 - scs),
            color="tab:blue",
            ls="--",
            lw=1,
            label=f"critical {q['friction_angle_critical']:.1f} deg",
        )
        axes[0].legend(loc="lower right", fontsize=8)
        axes[1].plot(ea, 100 * c["volumetric_strain"][shear], "k-")
        axes[1].invert_yaxis()
        axes[1].set(
            xlabel="axial strain (%)",
            ylabel="volumetric strain (%, contraction down)",
            title=f"dilatancy (max {q['dilatancy_angle']:.1f} deg)",
        )
        axes[2].plot(ea, c["coordination"][shear], "k-", label="coordination")
        ax2 = axes[2].twinx()
        ax2.plot(ea, c["porosity"][shear], color="tab:green", label="porosity")
        ax2.set_ylabel("porosity", color="tab:green")
        axes[2].set(xlabel="axial strain (%)", ylabel="contacts per body", title=f"E50 {q['e50'] / 1e6:.3g} MPa")
    else:
        axis = "sigma_z" if m["test"] == "oedometer" else "p"
        label = "axial stress (kPa)" if m["test"] == "oedometer" else "mean stress (kPa)"
        strain = "axial_strain" if m["test"] == "oedometer" else "volumetric_strain"
        held = np.array([s not in ("start", "set-up") for s in c["stage"]])
        good = held & (c[axis] > 0)
        axes[0].semilogx(c[axis][good] / 1e3, c["void_ratio"][good], "k.-")
        axes[0].set(xlabel=label, ylabel="void ratio", title=f"Cc {q.get('compression_index', float('nan')):.3g}")
        axes[1].plot(100 * c[strain][held], c[axis][held] / 1e3, "k.-")
        axes[1].set(
            xlabel=f"{strain.replace('_', ' ')} (%)",
            ylabel=label,
            title=f"modulus {q.get('constrained_modulus', float('nan')) / 1e6:.3g} MPa",
        )
        axes[2].plot(c[axis][held] / 1e3, c["coordination"][held], "k.-")
        axes[2].set(xlabel=label, ylabel="contacts per body", title="coordination")
    flags = "; ".join(result.flags) if result.flags else "quasi-static, at its target stresses"
    fig.suptitle(
        f"{m['test']} of {m['bodies']} bodies ({m.get('engine', 'yade').upper()}, {m['law']}, E {m['young']:.3g} Pa, "
        f"friction {m['friction']:g}), "
        f"{m['steps']} steps: {flags}",
        fontsize=10,
    )
    fig.tight_layout()
    return save_png(fig, path, dpi)
