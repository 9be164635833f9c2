"""Figures for docs/models.md: N_p by each method (with the TRT caustic), M_p for several
roughnesses, polar plots of the far-field function, and the quadrature convergence.

Run: python experiments/model_figures.py   (writes docs/figures/models_*.png, prints a table)
Uses only the public API; deterministic.
"""

import os

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hairjax  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "docs", "figures")


def direction(theta, phi):
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return jnp.asarray(
        np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)
    )


def azimuthal_methods():
    phi = np.linspace(-np.pi, np.pi, 1441)
    theta_o = 0.15
    wo, wi = direction(theta_o, 0.0), direction(-theta_o, phi)
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    methods = (
        ("reference", dict(azimuthal="reference"), "k-"),
        ("quadrature order 16", dict(order=16), "C0--"),
        ("quadrature order 64", dict(order=64), "C1:"),
        ("Marschner exact roots", dict(azimuthal="marschner"), "C2-"),
        ("Marschner cubic", dict(azimuthal="marschner_cubic"), "C3-."),
    )
    for ax, (p, name) in zip(axes, enumerate(("R", "TT", "TRT"))):
        # isolate lobe p: the difference of the sums up to p+1 and up to p
        params = hairjax.HairParams(1.55, [0.25], 0.3, 0.08, 0.0)
        for label, kw, style in methods:
            hi = hairjax.bcsdf_far(params, wo, wi, p_max=p + 1, residual=False, **kw)[:, 0]
            lo = hairjax.bcsdf_far(params, wo, wi, p_max=p, residual=False, **kw)[:, 0] if p else 0.0
            ax.plot(np.degrees(phi), np.asarray(hi - lo), style, lw=1, label=label)
        ax.set_title(f"{name} (p = {p}), beta_n = 0.08, far field")
        ax.set_xlabel("phi = phi_i - phi_o [deg]")
        ax.set_yscale("log")
        ax.set_ylim(1e-4, None)
    axes[0].set_ylabel("M_p A_p N_p on the specular cone")
    axes[2].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "models_azimuthal.png"), dpi=130)


def longitudinal():
    from hairjax._longitudinal import longitudinal_variance, mp  # the kernels themselves

    theta_i = np.linspace(-np.pi / 2, np.pi / 2, 721)
    theta_o = np.radians(30)
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for k, beta_m in enumerate((0.05, 0.1, 0.3, 0.6, 0.9)):
        v = float(longitudinal_variance(beta_m))
        for mode, style in (("exact", "-"), ("pbrt", ":")):
            m = mp(v, np.sin(theta_i), np.cos(theta_i), np.sin(theta_o), np.cos(theta_o), bessel=mode)
            ax.plot(
                np.degrees(theta_i),
                np.asarray(m),
                f"C{k}{style}",
                label=f"beta_m={beta_m} ({mode})" if mode == "exact" or k == 0 else None,
            )
    ax.set_yscale("log")
    ax.set_ylim(1e-3, 30)
    ax.set_xlabel("theta_i [deg] (theta_o = 30 deg; specular at -30)")
    ax.set_ylabel("M_0(theta_i)")
    ax.legend(fontsize=7)
    ax.set_title("d'Eon M_p, exact Bessel (solid) vs pbrt's I0 (dotted)")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "models_longitudinal.png"), dpi=130)


def polar():
    phi = np.linspace(-np.pi, np.pi, 721)
    params = hairjax.HairParams(1.55, [0.3, 0.55, 1.1], 0.25, 0.3, np.radians(2))
    fig, axes = plt.subplots(1, 3, figsize=(12, 4), subplot_kw={"projection": "polar"})
    for ax, theta_deg in zip(axes, (0, 30, 60)):
        theta = np.radians(theta_deg)
        val = np.asarray(hairjax.bcsdf_far(params, direction(theta, 0.0), direction(-theta, phi)))
        for c, col in enumerate(("r", "g", "b")):
            ax.plot(phi, val[:, c], col, lw=1)
        ax.set_rscale("symlog", linthresh=0.01)
        ax.set_title(f"theta_o = {theta_deg} deg (on the cone)", fontsize=9)
    fig.suptitle("far-field bcsdf_far(phi) per RGB channel, brown hair (sigma_a = 0.3, 0.55, 1.1)")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "models_polar.png"), dpi=130)


def convergence():
    phi = np.linspace(-np.pi, np.pi, 181)
    wo, wi = direction(0.3, 0.0), direction(-0.3, phi)
    orders = (4, 8, 16, 32, 64, 128)
    fig, ax = plt.subplots(figsize=(6, 4))
    rows = []
    for k, beta_n in enumerate((0.1, 0.3, 0.6)):
        params = hairjax.HairParams(1.55, [0.3, 0.6, 1.2], 0.3, beta_n, 0.03)
        ref = hairjax.bcsdf_far(params, wo, wi, azimuthal="reference")
        errs = [
            float(jnp.max(jnp.abs(hairjax.bcsdf_far(params, wo, wi, order=n) - ref)) / jnp.max(ref))
            for n in orders
        ]
        rows.append((beta_n, errs))
        ax.semilogy(orders, np.maximum(errs, 1e-17), f"C{k}o-", label=f"beta_n = {beta_n}")
    ax.set_xlabel("Gauss-Legendre nodes in gamma_i")
    ax.set_ylabel("max error / max value vs reference")
    ax.legend()
    ax.set_title("far-field quadrature: geometric convergence")
    fig.tight_layout()
    fig.savefig(os.path.join(OUT, "models_convergence.png"), dpi=130)
    print("| beta_n | " + " | ".join(f"n={n}" for n in orders) + " |")
    print("|---" * (len(orders) + 1) + "|")
    for beta_n, errs in rows:
        print(f"| {beta_n} | " + " | ".join(f"{e:.1e}" for e in errs) + " |")


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    azimuthal_methods()
    longitudinal()
    polar()
    convergence()
