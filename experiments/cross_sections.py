"""Figures and tables of docs/cross_sections.md: elliptical fibers through the exact 2D trace.

    python experiments/cross_sections.py            # all figures (about 2 minutes on 2 cores)

Writes docs/figures/cross_sections_{lobes,caustics,marschner,tracer,circle}.png and prints
the tables quoted in the doc. Public API only (plus the far-field kernel's per-lobe terms for
the tracer figure, which the public far field sums), fixed seeds, float64.
"""

import os
import sys

import jax
import jax.numpy as jnp
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
import hairjax  # noqa: E402
from hairjax import reference  # noqa: E402

FIGURES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "docs", "figures")
THETA_O = 0.3
PHI = np.linspace(-np.pi, np.pi, 721)


def _direction(theta, phi):
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def _far(params, section, phi_o=0.0, azimuthal="reference", order=64):
    """The far field on the specular cone (theta_i = -theta_o) against phi = phi_i - phi_o, first channel."""
    wo = _direction(THETA_O, phi_o)
    wi = _direction(-THETA_O, phi_o + PHI)
    value = jax.jit(hairjax.bcsdf_far, static_argnames=("azimuthal", "order"))(
        params, wo, wi, cross_section=section, azimuthal=azimuthal, order=order
    )
    return np.asarray(value)[:, 0]


def lobes_figure():
    """The far field of a light fiber against aspect, at two orientations and at random."""
    params = hairjax.HairParams(eta=1.55, sigma_a=0.25, beta_m=0.15, beta_n=0.15, alpha=0.0)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    for ax, rotation, title in zip(
        axes,
        (0.0, 0.5 * np.pi, None),
        ("a axis toward the light", "b axis toward the light", "random orientation"),
    ):
        for aspect in (1.0, 0.85, 0.7, 0.5):
            section = hairjax.Ellipse(1.0 / np.sqrt(aspect), np.sqrt(aspect), rotation)
            ax.plot(np.degrees(PHI), _far(params, section), label=f"aspect {aspect}")
        ax.set_title(title)
        ax.set_xlabel("phi_i - phi_o (deg)")
    axes[0].set_ylabel("far-field BCSDF on the specular cone")
    axes[0].legend()
    fig.suptitle("Equal-area ellipses, eta 1.55, sigma_a 0.25, beta_m = beta_n = 0.15, theta_o 0.3 rad")
    fig.tight_layout()
    fig.savefig(os.path.join(FIGURES, "cross_sections_lobes.png"), dpi=110)
    plt.close(fig)


def caustics_figure():
    """The TRT lobe against the rotation, at low roughness: the caustics move and split."""
    from hairjax._azimuthal import azimuthal_scale
    from hairjax._ellipse import Vec
    from hairjax._farfield import convolve, gauss, traced_paths

    rotations = np.linspace(0.0, np.pi, 91)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for ax, aspect in zip(axes, (0.85, 0.6)):
        psi = -rotations
        paths = traced_paths(
            jnp.asarray(1.55),
            jnp.asarray([0.0]),
            jnp.asarray(np.cos(THETA_O)),
            Vec(jnp.asarray(np.cos(psi)), jnp.asarray(np.sin(psi))),
            1.0,
            aspect,
            p_max=3,
            rule=gauss(16, 64),
        )
        trt = convolve(
            paths,
            jnp.broadcast_to(jnp.asarray(PHI), (rotations.size, PHI.size)),
            azimuthal_scale(jnp.asarray(0.05)),
            detector="logistic",
            rule=gauss(16, 64),
        )[2]
        image = np.log10(np.maximum(np.asarray(trt)[..., 0], 1e-4))
        ax.imshow(image, origin="lower", aspect="auto", cmap="magma", extent=[-180, 180, 0, 180])
        ax.set_title(f"TRT lobe, aspect {aspect} (log10 N_TRT A_TRT)")
        ax.set_xlabel("phi_i - phi_o (deg)")
        ax.set_ylabel("rotation of the ellipse relative to the light (deg)")
    fig.tight_layout()
    fig.savefig(os.path.join(FIGURES, "cross_sections_caustics.png"), dpi=110)
    plt.close(fig)


def marschner_figure():
    """Marschner 2003's eta* approximation against the exact elliptical far field."""
    params = hairjax.HairParams(eta=1.55, sigma_a=0.1, beta_m=0.1, beta_n=0.05, alpha=0.0)
    fig, axes = plt.subplots(2, 2, figsize=(12, 6.5), sharex=True)
    print("\nMarschner eta* against the exact far field (beta_n = 0.05), relative L1 difference:")
    for row, aspect in zip(axes, (0.9, 0.8)):
        for ax, rotation in zip(row, (0.0, 0.5 * np.pi)):
            section = hairjax.Ellipse(1.0, aspect, rotation)
            exact = _far(params, section)
            approx = _far(params, section, azimuthal="marschner")
            circle = _far(params, hairjax.Circle(), azimuthal="marschner")
            circle_exact = _far(params, hairjax.Circle())
            ax.semilogy(np.degrees(PHI), exact, label="exact (traced ellipse)")
            ax.semilogy(np.degrees(PHI), approx, "--", label="Marschner eta*")
            ax.semilogy(np.degrees(PHI), circle_exact, ":", color="grey", label="circle (exact)")
            ax.set_title(f"aspect {aspect}, rotation {np.degrees(rotation):.0f} deg")
            l1 = lambda a, b: np.sum(np.abs(a - b)) / np.sum(np.abs(b))  # noqa: E731
            print(
                f"  aspect {aspect}, rotation {np.degrees(rotation):3.0f} deg: eta* {l1(approx, exact):.3f}, "
                f"circle {l1(circle_exact, exact):.3f} (Marschner's own circle vs exact circle {l1(circle, circle_exact):.3f})"
            )
            ax.set_ylim(1e-3, None)
    axes[0][0].legend()
    for ax in axes[1]:
        ax.set_xlabel("phi_i - phi_o (deg)")
    fig.tight_layout()
    fig.savefig(os.path.join(FIGURES, "cross_sections_marschner.png"), dpi=110)
    plt.close(fig)


def tracer_figure():
    """The far field's lobes against a histogram of rays traced in 3D (the test's comparison)."""
    from hairjax._azimuthal import azimuthal_scale
    from hairjax._ellipse import Vec
    from hairjax._farfield import convolve, gauss, traced_paths

    eta, sigma, phi_o, aspect, rotation, n = 1.55, 0.2, 0.4, 0.6, 0.6, 400_000
    s = float(azimuthal_scale(0.05))
    rng = np.random.default_rng(20261219)
    h = rng.uniform(-1.0, 1.0, n)
    res = reference.trace_all(
        _direction(THETA_O, phi_o - rotation) * np.ones((n, 1)),
        h,
        eta,
        sigma,
        3,
        shape=reference.Ellipse(1.0, aspect),
    )
    edges = np.radians(np.arange(-180, 181, 2))
    psi = phi_o - rotation
    paths = traced_paths(
        jnp.asarray(eta),
        jnp.asarray([sigma]),
        jnp.asarray(np.cos(THETA_O)),
        Vec(jnp.asarray(np.cos(psi)), jnp.asarray(np.sin(psi))),
        1.0,
        aspect,
        p_max=3,
        rule=gauss(16, 256),
    )
    lobes = convolve(paths, jnp.asarray(PHI), jnp.asarray(s), detector="logistic", rule=gauss(16, 256))
    fig, ax = plt.subplots(figsize=(8, 4))
    lo, hi = 1.0 / (1.0 + np.exp(np.pi / s)), 1.0 / (1.0 + np.exp(-np.pi / s))
    for p, name in enumerate(("R", "TT", "TRT")):
        y = lo + rng.uniform(0.0, 1.0, n) * (hi - lo)
        spread = reference.wrap_angle(res.phi_diff[p] - s * np.log(1.0 / y - 1.0))
        weight = np.where(res.tir[p], 0.0, res.throughput[p])
        counts = np.histogram(spread, bins=edges, weights=weight)[0] / (n * np.diff(edges))
        (line,) = ax.semilogy(np.degrees(PHI), np.asarray(lobes[p])[:, 0], label=f"{name}: far-field kernel")
        ax.semilogy(
            np.degrees(0.5 * (edges[1:] + edges[:-1])),
            counts,
            ".",
            color=line.get_color(),
            label=f"{name}: 3D tracer, {n:.0e} rays",
        )
    ax.set_ylim(1e-3, None)
    ax.set_xlabel("phi_i - phi_o (deg)")
    ax.set_ylabel("N_p A_p (per radian)")
    ax.set_title(f"aspect {aspect}, rotation {np.degrees(rotation):.0f} deg, beta_n 0.05, sigma_a {sigma}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(os.path.join(FIGURES, "cross_sections_tracer.png"), dpi=110)
    plt.close(fig)


def circle_figure():
    """When is a circle good enough? The far field's largest relative difference from the circle's."""
    aspects = np.array([0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.98, 1.0])
    rng = np.random.default_rng(7)
    n = 512
    theta_o, theta_i = rng.uniform(-1.2, 1.2, n), rng.uniform(-1.2, 1.2, n)
    phi_o, phi_i = rng.uniform(-np.pi, np.pi, n), rng.uniform(-np.pi, np.pi, n)
    wo, wi = _direction(theta_o, phi_o), _direction(theta_i, phi_i)
    far = jax.jit(hairjax.bcsdf_far)
    fig, ax = plt.subplots(figsize=(7, 4))
    print(
        "\nlargest difference of the far field from the equal-area circle's, relative to the circle's peak:"
    )
    for beta in (0.15, 0.3, 0.5):
        params = hairjax.HairParams(eta=1.55, sigma_a=[0.2, 0.4, 0.8], beta_m=beta, beta_n=beta, alpha=0.03)
        circle = np.asarray(far(params, wo, wi))
        row = []
        for aspect in aspects:
            value = np.asarray(
                far(params, wo, wi, cross_section=hairjax.Ellipse(aspect**-0.5, aspect**0.5, None))
            )
            row.append(np.max(np.abs(value - circle)) / circle.max())
        ax.semilogy(aspects, np.maximum(row, 1e-16), "o-", label=f"beta_m = beta_n = {beta}")
        print(f"  beta {beta}: " + ", ".join(f"{k}: {e:.2g}" for k, e in zip(aspects, row)))
    ax.axhline(1e-2, color="grey", lw=0.5)
    ax.set_xlabel("aspect b / a (equal area, random orientation)")
    ax.set_ylabel("max |difference from the circle| / circle's peak")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(FIGURES, "cross_sections_circle.png"), dpi=110)
    plt.close(fig)


def main(argv):
    only = set(argv[1:])
    for name, fn in (
        ("lobes", lobes_figure),
        ("caustics", caustics_figure),
        ("marschner", marschner_figure),
        ("tracer", tracer_figure),
        ("circle", circle_figure),
    ):
        if not only or name in only:
            fn()
            print(f"wrote docs/figures/cross_sections_{name}.png")


if __name__ == "__main__":
    main(sys.argv)
