"""Figures for docs/theory.md: the Bravais indices, the 2D-vs-3D error, A_p(h).

Run: python experiments/theory_figures.py   (writes docs/figures/theory_*.png)
Uses only the public API; deterministic.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hairjax  # noqa: E402
from hairjax import reference  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "docs", "figures")


def bravais():
    theta = np.radians(np.linspace(0, 89, 400))
    fig, ax = plt.subplots(figsize=(6, 4))
    for eta, style in ((1.33, ":"), (1.55, "-"), (2.0, "--")):
        ax.plot(
            np.degrees(theta),
            hairjax.bravais_index(theta, eta),
            "C0" + style,
            label=f"eta' (Bravais), eta={eta}",
        )
        ax.plot(
            np.degrees(theta),
            hairjax.anti_bravais_index(theta, eta),
            "C3" + style,
            label=f"eta'' (anti-Bravais), eta={eta}",
        )
    ax.set_ylim(0, 6)
    ax.set_xlabel("inclination theta to the normal plane [deg]")
    ax.set_ylabel("projected index")
    ax.axhline(2.0, color="0.6", lw=0.8)
    ax.text(2, 2.05, "eta' = 2: TRT caustic merges", fontsize=8, color="0.4")
    ax.legend(fontsize=7)
    ax.set_title("Bravais and anti-Bravais indices (eta' eta'' = eta^2)")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "theory_bravais.png"), dpi=130)


def error_2d_3d():
    theta = np.radians(np.linspace(-89.9, 89.9, 361))[:, None]
    h = np.linspace(-1, 1, 401)[None, :]
    eta = 1.55
    r_s, r_p = hairjax.fresnel_components(h, theta, eta)
    ref_s, ref_p = reference.fresnel_3d(np.cos(theta) * np.sqrt(1 - h * h), eta)
    # The classic mistake: anti-Bravais index in Snell's law for the parallel term.
    eta2 = np.asarray(hairjax.anti_bravais_index(theta, eta))
    cos_gi = np.sqrt(np.clip(1 - h * h, 0, 1))
    sin_gt = np.clip(h / eta2, -1, 1)
    cos_gt = np.sqrt(1 - sin_gt**2)
    with np.errstate(invalid="ignore", divide="ignore"):
        wrong = ((eta2 * cos_gi - cos_gt) / (eta2 * cos_gi + cos_gt)) ** 2
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    err = np.maximum(np.abs(np.asarray(r_s) - ref_s), np.abs(np.asarray(r_p) - ref_p))
    im = axes[0].imshow(
        np.log10(err + 1e-18), extent=[-1, 1, -89.9, 89.9], aspect="auto", origin="lower", cmap="viridis"
    )
    fig.colorbar(im, ax=axes[0], label="log10 max(|r_s - R_s^3D|, |r_p - R_p^3D|)")
    axes[0].set_title(f"projected Fresnel vs 3D (max {err.max():.1e})")
    axes[0].set_xlabel("h")
    axes[0].set_ylabel("theta [deg]")
    im = axes[1].imshow(
        np.abs(wrong - ref_p), extent=[-1, 1, -89.9, 89.9], aspect="auto", origin="lower", cmap="magma"
    )
    fig.colorbar(im, ax=axes[1], label="|r_p(eta'' in Snell) - R_p^3D|")
    axes[1].set_title(f"eta'' used in Snell's law (max {np.nanmax(np.abs(wrong - ref_p)):.2f})")
    axes[1].set_xlabel("h")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "theory_error_2d_3d.png"), dpi=130)
    return float(err.max())


def attenuation():
    h = np.linspace(-1, 1, 401)
    sigma_a = np.array([0.25, 0.5, 1.0])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    for ax, theta_deg in zip(axes, (0, 30, 60)):
        theta = np.radians(theta_deg)
        for p, name in enumerate(("R", "TT", "TRT")):
            a = np.asarray(hairjax.attenuation(p, h, theta, 1.55, sigma_a))
            ax.plot(h, a[:, 1], f"C{p}", label=f"A_{p} ({name})")
            ax.fill_between(h, a[:, 2], a[:, 0], color=f"C{p}", alpha=0.2)
        res = np.asarray(hairjax.attenuation_residual(3, h, theta, 1.55, sigma_a))
        ax.plot(h, res[:, 1], "C3", label="residual p >= 3")
        ax.set_title(f"theta = {theta_deg} deg, eta = 1.55")
        ax.set_xlabel("h")
    axes[0].set_ylabel("A_p (band: sigma_a 0.25..1, line: 0.5)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "theory_attenuation.png"), dpi=130)


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    bravais()
    e = error_2d_3d()
    attenuation()
    print(f"max |projected - 3D| Fresnel error over the grid: {e:.2e}")
