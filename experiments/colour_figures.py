"""Figures and numbers for docs/colour.md: melanin spectra and RGB coefficients, lobe plots in
colour, hair colour charts (pbrt melanin and Blender), Chiang's colour map against the single
fiber's, and the accuracy figures the page quotes.

Run: python experiments/colour_figures.py   (writes docs/figures/colour_*.png, prints tables)
Uses only the public API (hairjax, hairjax.plot); deterministic (fixed seed).
"""

import os
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import colour  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402

import hairjax  # noqa: E402
from hairjax import plot  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "..", "docs", "figures")
PBRT = np.array([[0.419, 0.697, 1.37], [0.187, 0.4, 1.05]])
FINE = np.arange(360.0, 781.0, 1.0)
WL31 = np.arange(400.0, 701.0, 10.0)


def save(fig, name):
    fig.savefig(os.path.join(OUT, name), dpi=110, bbox_inches="tight")
    plt.close(fig)
    print(f"wrote docs/figures/{name}")


# --- Numbers ------------------------------------------------------------------------------------


def spectral_vs_pbrt():
    """RGB coefficients from the spectra by spectrum_to_rgb (the small-absorption limit)."""
    derived = np.stack(
        [
            np.asarray(
                hairjax.spectrum_to_rgb(hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=FINE), FINE)
            ),
            np.asarray(
                hairjax.spectrum_to_rgb(hairjax.sigma_a_from_melanin(0.0, 1.0, wavelengths=FINE), FINE)
            ),
        ]
    )
    print("\n## Spectral -> RGB coefficients (spectrum_to_rgb of the curves, 360-780 nm at 1 nm) vs pbrt")
    print("| pigment | channel | pbrt | from spectra | relative |")
    print("|---|---|---|---|---|")
    for i, name in enumerate(("eumelanin", "pheomelanin")):
        for c, ch in enumerate("RGB"):
            print(
                f"| {name} | {ch} | {PBRT[i, c]:.3f} | {derived[i, c]:.4f} | {derived[i, c] / PBRT[i, c] - 1:+.2%} |"
            )
    return derived


def effective_wavelengths():
    """Scale s and three wavelengths with s * sigma(lambda_c) closest to pbrt's six numbers
    (least squares in log, optimistix Levenberg-Marquardt)."""

    def residual(x, _):
        log_s, lam = x[0], x[1:]
        eu = hairjax.sigma_a_from_melanin(1.0, 0.0, wavelengths=lam)
        pheo = hairjax.sigma_a_from_melanin(0.0, 1.0, wavelengths=lam)
        return (jnp.log(jnp.stack([eu, pheo])) + log_s - jnp.log(PBRT)).ravel()

    sol = optx.least_squares(
        residual, optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12), jnp.array([0.0, 650.0, 550.0, 450.0])
    )
    x = np.asarray(sol.value)
    rel = np.exp(np.asarray(residual(sol.value, None))) - 1
    print("\n## pbrt's constants as point samples of the same laws")
    print(
        f"wavelengths (nm) = {x[1]:.1f}, {x[2]:.1f}, {x[3]:.1f}; scale on top of hairjax's = {np.exp(x[0]):.4f}"
    )
    print("relative residuals (eu R G B, pheo R G B): " + ", ".join(f"{r:+.2%}" for r in rel))
    return x


def concentration_dependence(concentrations=(0.02, 0.05, 0.1, 0.2, 0.3, 0.5, 0.8, 1.0, 1.3, 1.6, 2.0, 2.5)):
    """RGB coefficient that makes an RGB fiber render the colour of the spectral fiber, per unit
    concentration: sigma_a_from_fiber_color(spectrum_to_rgb(albedo(lambda))) / c, per channel
    (n/a where the spectral fiber's sRGB channel falls below what any single RGB fiber reaches)."""
    rows = []
    for pigment in (0, 1):
        for c in concentrations:
            sig = hairjax.sigma_a_from_melanin(c * (pigment == 0), c * (pigment == 1), wavelengths=FINE)
            rgb = np.asarray(hairjax.fiber_color(hairjax.HairParams(sigma_a=sig), wavelengths=FINE))
            s = np.full(3, np.nan)
            for ch in range(3):
                try:
                    s[ch] = (
                        float(
                            hairjax.sigma_a_from_fiber_color(jnp.asarray([min(max(rgb[ch], 1e-9), 1.0)]))[0]
                        )
                        / c
                    )
                except Exception:  # noqa: BLE001 - below the single fiber's floor
                    pass
            rows.append((pigment, c, rgb, s))
    print("\n## RGB coefficient per unit concentration that reproduces the spectral fiber's colour")
    print("| pigment | c | sRGB of spectral fiber | sigma_rgb / c | vs pbrt |")
    print("|---|---|---|---|---|")
    for pigment, c, rgb, s in rows:
        if c not in (0.02, 0.3, 1.0, 1.6, 2.5):
            continue
        name = ("eumelanin", "pheomelanin")[pigment]
        vs = s / PBRT[pigment] - 1
        print(
            f"| {name} | {c:g} | {', '.join(f'{x:.3f}' for x in rgb)} | "
            + ", ".join("n/a" if np.isnan(x) else f"{x:.3f}" for x in s)
            + " | "
            + ", ".join("n/a" if np.isnan(v) else f"{v:+.1%}" for v in vs)
            + " |"
        )
    return rows


def spectrum_to_rgb_error():
    """Max |ours - colour-science| over random and smooth spectra on several grids."""
    rng = np.random.default_rng(0)
    worst = 0.0
    for wl in (WL31, np.arange(360.0, 781.0, 5.0), FINE, np.arange(420.0, 681.0, 7.5)):
        spectra = np.concatenate(
            [rng.uniform(0, 1, (64, wl.size)), 0.5 + 0.5 * np.sin(np.outer(np.arange(1, 9), wl / 50.0))]
        )
        shape = colour.SpectralShape(wl[0], wl[-1], wl[1] - wl[0])
        cmfs, d65 = colour.MSDS_CMFS["CIE 1931 2 Degree Standard Observer"], colour.SDS_ILLUMINANTS["D65"]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            xyz = colour.sd_to_XYZ(spectra, cmfs, d65, method="Integration", shape=shape)
            white = colour.sd_to_XYZ(np.ones(wl.size), cmfs, d65, method="Integration", shape=shape)
        ref = colour.XYZ_to_RGB(xyz / 100, "sRGB") / colour.XYZ_to_RGB(white / 100, "sRGB")
        worst = max(
            worst, float(np.max(np.abs(np.asarray(hairjax.spectrum_to_rgb(jnp.asarray(spectra), wl)) - ref)))
        )
    print(
        f"\nspectrum_to_rgb vs colour-science sd_to_XYZ/XYZ_to_RGB: max abs difference {worst:.1e} (4 grids, 72 spectra each)"
    )
    return worst


def round_trips():
    print("\n## Round trips (max relative error)")
    for dtype in (jnp.float32, jnp.float64):
        c = jnp.asarray(np.linspace(0.02, 1.0, 99), dtype)[:, None] * jnp.ones(3, dtype)
        b = jnp.asarray(0.3, dtype)
        back = hairjax.color_from_sigma_a(hairjax.sigma_a_from_color(c, b), b)
        chiang = float(jnp.max(jnp.abs(back / c - 1)))
        target = jnp.asarray(np.linspace(0.11, 1.0, 90), dtype)[:, None] * jnp.ones(3, dtype)
        sigma = hairjax.sigma_a_from_fiber_color(target)
        fiber = float(
            jnp.max(
                jnp.abs(
                    hairjax.fiber_albedo(hairjax.HairParams(eta=jnp.asarray(1.55, dtype), sigma_a=sigma))
                    / target
                    - 1
                )
            )
        )
        print(
            f"{jnp.dtype(dtype).name}: Chiang colour -> sigma_a -> colour {chiang:.1e}; single fiber colour -> sigma_a -> colour {fiber:.1e}"
        )


def chiang_vs_fiber_table():
    c = jnp.array([0.9, 0.7, 0.5, 0.3, 0.2, 0.12])[:, None]
    chiang = np.asarray(hairjax.sigma_a_from_color(c, 0.3))[:, 0]
    fiber = np.asarray(hairjax.sigma_a_from_fiber_color(c))[:, 0]
    print("\n## sigma_a for a target colour: Chiang (beta_n 0.3) vs single fiber (eta 1.55)")
    print("| target | Chiang | single fiber | ratio |")
    print("|---|---|---|---|")
    for x, a, b in zip(np.asarray(c)[:, 0], chiang, fiber):
        print(f"| {x:.2f} | {a:.4f} | {b:.3f} | {b / a:.0f} |")


# --- Figures -------------------------------------------------------------------------------------


def fig_melanin_spectra(lam):
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    plot.melanin_spectra(ax=ax, rgb_wavelengths=tuple(lam[1:]))
    save(fig, "colour_melanin_spectra.png")


def fig_concentration(rows):
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=False)
    for pigment, ax in enumerate(axes):
        sel = [r for r in rows if r[0] == pigment]
        cs = np.array([r[1] for r in sel])
        s = np.stack([r[3] for r in sel])
        for ch, col in enumerate(plot.RGB_CHANNEL_COLORS):
            ax.semilogx(cs, s[:, ch], "o-", color=col, label=f"{'RGB'[ch]}: via one fiber's colour")
            ax.axhline(PBRT[pigment, ch], color=col, ls=":", lw=1)
        ax.set_xlabel("concentration")
        ax.set_title(
            ("eumelanin", "pheomelanin")[pigment] + ": RGB sigma_a per unit concentration", fontsize=9
        )
        ax.set_facecolor("0.2")
    axes[0].set_ylabel("sigma_rgb / c  (dotted: pbrt)")
    axes[0].legend(fontsize=7)
    save(fig, "colour_rgb_vs_concentration.png")


def fig_lobes():
    brown = hairjax.HairParams.from_degrees(
        sigma_a=hairjax.sigma_a_from_melanin(1.3, 0.2), beta_m=0.3, beta_n=0.3, alpha_deg=2.0
    )
    blonde_sig = hairjax.sigma_a_from_melanin(0.25, 0.15, wavelengths=WL31)
    blonde = hairjax.HairParams.from_degrees(sigma_a=blonde_sig, beta_m=0.25, beta_n=0.3, alpha_deg=2.0)
    for name, fn, theta in (
        ("azimuthal", plot.azimuthal_lobes, 0.3),
        ("longitudinal", plot.longitudinal_lobes, 0.5),
    ):
        fig = plt.figure(figsize=(11, 11))
        fn(brown, theta, ax=fig.add_subplot(221, projection="polar"))
        fn(brown, theta, ax=fig.add_subplot(222, projection="polar"), mode="lobes", rscale="sqrt")
        fn(blonde, theta, ax=fig.add_subplot(223, projection="polar"), wavelengths=WL31)
        fn(
            blonde,
            theta,
            ax=fig.add_subplot(224, projection="polar"),
            wavelengths=WL31,
            mode="lobes",
            rscale="sqrt",
        )
        fig.text(
            0.5,
            0.995,
            "top: brown (eumelanin 1.3, pheomelanin 0.2), RGB; bottom: blonde (0.25, 0.15), 31 wavelengths",
            ha="center",
            va="top",
            fontsize=10,
        )
        fig.tight_layout(rect=(0, 0, 1, 0.98))
        save(fig, f"colour_lobes_{name}.png")


def fig_charts():
    fig, axes = plt.subplots(2, 2, figsize=(14, 7.5))
    plot.hair_color_chart(ax=axes[0, 0])
    plot.hair_color_chart(ax=axes[0, 1], wavelengths=WL31)
    plot.hair_color_chart(ax=axes[1, 0], model="chiang")
    plot.hair_color_chart(ax=axes[1, 1], model="chiang", wavelengths=WL31)
    fig.tight_layout()
    save(fig, "colour_chart_melanin.png")
    fig, axes = plt.subplots(1, 2, figsize=(15, 3.8))
    plot.blender_color_chart(ax=axes[0])
    plot.blender_color_chart(ax=axes[1], model="chiang")
    fig.tight_layout()
    save(fig, "colour_chart_blender.png")


def fig_sigma_from_color():
    c = np.linspace(0.11, 1.0, 200)
    fig, ax = plt.subplots(figsize=(7, 4))
    for b in (0.2, 0.3, 0.5, 0.8):
        ax.semilogy(
            c,
            np.asarray(hairjax.sigma_a_from_color(jnp.asarray(c)[:, None], b))[:, 0],
            label=f"Chiang 2016, beta_n = {b}",
        )
    ax.semilogy(
        c,
        np.asarray(hairjax.sigma_a_from_fiber_color(jnp.asarray(c)[:, None]))[:, 0],
        "k",
        lw=2.5,
        label="single fiber (eta 1.55, uniform light)",
    )
    ax.semilogy(
        c,
        np.asarray(hairjax.sigma_a_from_fiber_color(jnp.asarray(c)[:, None], theta=0.0))[:, 0],
        "k--",
        lw=1.5,
        label="single fiber, normal incidence",
    )
    ax.set_xlabel("target colour (one channel, linear)")
    ax.set_ylabel("sigma_a per unit radius")
    ax.set_ylim(1e-4, 30)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("Absorption for a target colour: a head of hair (Chiang) vs one fiber", fontsize=9)
    save(fig, "colour_sigma_from_color.png")


def main():
    os.makedirs(OUT, exist_ok=True)
    spectral_vs_pbrt()
    lam = effective_wavelengths()
    rows = concentration_dependence()
    spectrum_to_rgb_error()
    round_trips()
    chiang_vs_fiber_table()
    print(
        f"\nBlender / pbrt constants: eumelanin {np.array([0.506, 0.841, 1.653]) / PBRT[0]}, pheomelanin {np.array([0.343, 0.733, 1.924]) / PBRT[1]}"
    )
    fig_melanin_spectra(lam)
    fig_concentration(rows)
    fig_lobes()
    fig_charts()
    fig_sigma_from_color()


if __name__ == "__main__":
    main()
