"""Fitting the cross-section: what a circular fit makes of an elliptical fiber (docs/fitting.md §7).

The fiber: brown hair (eta 1.55, sigma_a (0.545, 0.906, 1.781) per radius of the circle of
equal area, beta_m 0.25, beta_n 0.3, tilt 2.5 deg), elliptical with aspect b / a = 0.7 (the
equal-area ellipse) and its major axis at 30 deg. Data from the independent 3D ray tracer
(hairjax.simulate(source="reference")), five light inclinations, azimuthal and
incidence-plane scans, 1 % noise and a floor of 0.1 % of the peak, unknown scale, fixed seeds:

- "lobes": the model's roughness lobes on the traced smooth fiber (point detectors), so that
  only the cross-section can make a model disagree with the data;
- "spreads": the tracer's tilt and azimuthal spreads (0.5 deg aperture), which are not the
  model's lobes.

First the far field's quadrature error for this ellipse (hairjax.bcsdf_far at several orders
against its 4096-node reference, and the random orientation's rule over the rotation), which
sets the order of elliptical fits. Fits: hairjax.fit with the circle (the default), with
cross_section="ellipse" and with cross_section="random". Then the circular fit's bias against the aspect (rotation 30 deg)
and against the rotation (aspect 0.7), on lobe data of a smaller scan set.

Prints the tables and writes docs/figures/fit_shape_scans.png (data and fits) and
docs/figures/fit_shape_bias.png.

    python experiments/fit_shape.py            # everything (an hour or so on 2 CPU cores)
    python experiments/fit_shape.py --quick    # smaller scan sets, fewer rays
    python experiments/fit_shape.py --accuracy # only the accuracy table (minutes)
"""

import argparse
import math
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import hairjax  # noqa: E402

TRUTH = hairjax.HairParams.from_degrees(
    eta=1.55, sigma_a=(0.545, 0.906, 1.781), beta_m=0.25, beta_n=0.3, alpha_deg=2.5
)
SCALE, ASPECT, ROTATION_DEG = 2.0, 0.7, 30.0
FIGURES = os.path.join(os.path.dirname(__file__), "..", "docs", "figures")


def ellipse(aspect=ASPECT, rotation_deg=ROTATION_DEG):
    return hairjax.Ellipse(
        aspect**-0.5, aspect**0.5, None if rotation_deg is None else math.radians(rotation_deg)
    )


def simulate(geometry, roughness, section, rays, seed):
    """1 % noise plus a floor of 0.1 % of each channel's peak (what the fit assumes without sigma)."""
    noise = dict(noise_relative=0.01, noise_additive=0.001, scale=SCALE, seed=seed, cross_section=section)
    if roughness == "lobes":
        return hairjax.simulate(
            TRUTH, geometry, source="reference", roughness="lobes", rays=rays, aperture_deg=0.0, **noise
        )
    return hairjax.simulate(TRUTH, geometry, source="reference", rays=rays, aperture_deg=0.5, **noise)


def row(label, r, seconds):
    sig = np.asarray(r.params.sigma_a) / np.asarray(TRUTH.sigma_a) - 1.0
    shape = "" if r.aspect is None else f"{r.aspect:.4f}"
    rot = "" if r.rotation is None else f"{math.degrees(r.rotation):.2f}"
    return (
        f"| {label} | {100 * (float(r.params.eta) / 1.55 - 1):+.2f} | "
        f"{' / '.join(f'{100 * x:+.1f}' for x in sig)} | {float(r.params.beta_m):.3f} | {float(r.params.beta_n):.3f} | "
        f"{math.degrees(float(r.params.alpha)):.2f} | {shape} | {rot} | {r.chi2_per_dof:.3g} | "
        f"{'yes' if r.trustworthy else 'no'} | {seconds:.0f} |"
    )


HEAD = (
    "| data, fit | eta off % | sigma_a off % (r / g / b) | beta_m | beta_n | tilt deg | aspect | rotation deg | "
    "chi2/dof | trustworthy | fit s |\n|---|---|---|---|---|---|---|---|---|---|---|"
)


def fit(data, label, results, **kw):
    t = time.perf_counter()
    r = hairjax.fit(data, **kw)
    seconds = time.perf_counter() - t
    results[label] = r
    print(row(label, r, seconds), flush=True)
    for w in r.warnings:
        print(f"    warning: {w[:160]}")
    return r


def scans_figure(data, fits, path):
    """On-cone azimuthal scans at two light inclinations: data, circular and elliptical fits, residuals."""
    ti, to = np.degrees(np.asarray(data.theta_i)), np.degrees(np.asarray(data.theta_o))
    po = np.degrees(np.asarray(data.phi_o))
    fig, axes = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.4]})
    colours = ("tab:red", "tab:green", "tab:blue")
    for col, t in enumerate((-40.0, 20.0)):
        sel = np.nonzero(np.isclose(ti, t) & np.isclose(to, -t))[0]
        sel = sel[np.argsort(po[sel])]
        ax, ax_r = axes[0, col], axes[1, col]
        for c, colour in enumerate(colours):
            v = np.asarray(data.value)[sel, c]
            s = np.asarray(data.sigma)[sel, c]
            ax.plot(
                po[sel], v, ".", color=colour, ms=4, label=f"data {data.channels[c]}" if col == 0 else None
            )
            for (name, r), style in zip(fits.items(), ("--", "-")):
                ax.plot(
                    po[sel],
                    r.model[sel, c],
                    style,
                    color=colour,
                    lw=1,
                    label=f"{name} fit" if (col == 0 and c == 0) else None,
                )
                ax_r.plot(po[sel], (r.model[sel, c] - v) / s, style, color=colour, lw=0.8)
        ax.set_yscale("log")
        ax.set_title(f"theta_i = {t:g} deg, on the cone")
        ax_r.set_xlabel("phi_o (deg)")
        ax_r.axhline(0, color="k", lw=0.5)
        ax_r.set_yscale("symlog", linthresh=3.0)
    axes[0, 0].set_ylabel("reading")
    axes[1, 0].set_ylabel("(fit - data) / sigma")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(
        "Elliptical fiber (aspect 0.7, 30 deg) from the 3D tracer: circular (dashed) and elliptical (solid) fits"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bias_figure(sweeps, path):
    """The circular fit's bias in eta and sigma_a, and chi^2/dof of both fits, against aspect and rotation.

    ``sweeps``: [(values, xlabel, circular results, elliptical results or None per value)].
    """
    fig, axes = plt.subplots(2, len(sweeps), figsize=(5.2 * len(sweeps), 6.4), sharex="col")
    for col, (xs, xlabel, circles, ellipses) in enumerate(sweeps):
        ax, ax_c = axes[0, col], axes[1, col]
        ax.plot(xs, [100 * (float(r.params.eta) / 1.55 - 1) for r in circles], "ko-", label="eta")
        sig = np.array(
            [100 * (np.asarray(r.params.sigma_a) / np.asarray(TRUTH.sigma_a) - 1) for r in circles]
        )
        for c, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
            ax.plot(xs, sig[:, c], "s-", color=colour, ms=3, lw=0.8, label=f"sigma_a {'rgb'[c]}")
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("circular fit - truth (%)")
        ax.legend(fontsize=7)
        ax_c.semilogy(xs, [r.chi2_per_dof for r in circles], "ko-", label="circular fit")
        pairs = [(x, r.chi2_per_dof) for x, r in zip(xs, ellipses) if r is not None]
        if pairs:
            ax_c.semilogy(*zip(*pairs), "D--", color="tab:purple", label="elliptical fit")
        ax_c.axhline(1, color="k", lw=0.5)
        ax_c.set_ylabel("chi2 / dof")
        ax_c.set_xlabel(xlabel)
        ax_c.legend(fontsize=7)
    fig.suptitle("Elliptical fibers (3D tracer, model lobes): what a circular fit makes of them")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def quadrature_table(geometry):
    """rms and max relative error of bcsdf_far against its reference rule, by order (and orientations)."""
    wo = hairjax.io.direction(geometry["theta_o"], geometry["phi_o"])
    wi = hairjax.io.direction(geometry["theta_i"], geometry["phi_i"])
    far = jax.jit(hairjax.bcsdf_far, static_argnames=("order", "azimuthal"))

    def errors(value, ref):
        value, ref = np.asarray(value), np.asarray(ref)
        return np.sqrt(np.mean(((value - ref) / ref) ** 2)), np.max(np.abs(value - ref)) / np.max(ref)

    print("| section | rule | rms relative error | max error / peak |\n|---|---|---|---|")
    for name, section in (("circle", hairjax.Circle()), ("ellipse 0.7, 30 deg", ellipse())):
        ref = far(TRUTH, wo, wi, cross_section=section, azimuthal="reference")
        for order in (32, 64, 128, 256, 512):
            rms, peak = errors(far(TRUTH, wo, wi, cross_section=section, order=order), ref)
            print(f"| {name} | order {order} | {rms:.2g} | {peak:.2g} |")
    ref = far(
        TRUTH,
        wo,
        wi,
        order=512,
        cross_section=hairjax.Ellipse(ASPECT**-0.5, ASPECT**0.5, None, orientations=64),
    )
    for n in (8, 16, 32):
        section = hairjax.Ellipse(ASPECT**-0.5, ASPECT**0.5, None, orientations=n)
        rms, peak = errors(far(TRUTH, wo, wi, order=256, cross_section=section), ref)
        print(f"| random 0.7 | {n} orientations, order 256 (vs 64, order 512) | {rms:.2g} | {peak:.2g} |")
    # The "lobes" tracer source against the model's reference rule: equal for the circle; for the
    # ellipse the model's residual lobe (p >= 3) is an approximation, seen far from every lobe.
    for name, section in (("circle", hairjax.Circle()), ("ellipse 0.7, 30 deg", ellipse())):
        ref = np.asarray(far(TRUTH, wo, wi, cross_section=section, azimuthal="reference"))
        traced = hairjax.simulate(
            TRUTH,
            geometry,
            source="reference",
            roughness="lobes",
            rays=2048,
            aperture_deg=0.0,
            noise_relative=1e-12,
            cross_section=section,
        ).value
        rel = np.abs(np.asarray(traced) / ref - 1)
        far_off = ref < 1e-3 * ref.max(axis=0)
        print(
            f"| {name} | lobe tracer (2048 rays) vs reference rule | {np.sqrt(np.mean(rel**2)):.2g} | "
            f"{np.max(np.abs(np.asarray(traced) - ref)) / ref.max():.2g} (max relative {rel.max():.2g}; "
            f"{rel[~far_off].max():.2g} where > 1e-3 of the peak) |"
        )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--accuracy", action="store_true", help="only the table of quadrature and tracer errors")
    args = ap.parse_args()
    os.makedirs(FIGURES, exist_ok=True)
    big = hairjax.scan_geometry(n_phi=24 if args.quick else 48, n_theta=12 if args.quick else 32)
    small = hairjax.scan_geometry(theta_i_deg=(-30.0, 0.0, 30.0), n_phi=24, n_theta=12)
    rays_lobes, rays_spreads = (1024, 100_000) if args.quick else (2048, 400_000)
    print(f"jax {jax.__version__}, float64\n")
    quadrature_table(small)
    if args.accuracy:
        return
    print(f"\n{big['theta_i'].size} readings x 3 channels per data set\n")
    print(HEAD)
    results = {}
    lobes = simulate(big, "lobes", ellipse(), rays_lobes, seed=11)
    fit(lobes, "tracer (lobes), circle", results)
    fit(lobes, "tracer (lobes), ellipse", results, cross_section="ellipse", order=512)
    fit(lobes, "tracer (lobes), random", results, cross_section="random")
    spreads = simulate(big, "spreads", ellipse(), rays_spreads, seed=12)
    fit(spreads, "tracer (spreads), circle", results, aperture_deg=0.5)
    fit(spreads, "tracer (spreads), ellipse", results, cross_section="ellipse", order=512, aperture_deg=0.5)
    scans_figure(
        lobes,
        {"circular": results["tracer (lobes), circle"], "elliptical": results["tracer (lobes), ellipse"]},
        os.path.join(FIGURES, "fit_shape_scans.png"),
    )

    print(
        "\nThe circular fit's bias, tracer (lobes) data of "
        f"{small['theta_i'].size} readings; then the elliptical fit of the same data:\n"
    )
    print(HEAD)
    aspects, rotations = (0.55, 0.7, 0.85, 1.0), (0.0, 30.0, 60.0, 90.0)
    sweeps = [
        (aspects, "aspect (rotation 30 deg)", [], []),
        (rotations, "rotation, deg (aspect 0.7)", [], []),
    ]
    for k in aspects:
        d = simulate(small, "lobes", ellipse(k), rays_lobes, seed=21)
        sweeps[0][2].append(fit(d, f"aspect {k:g}, rotation 30, circle", results))
        sweeps[0][3].append(
            None
            if k == 1
            else fit(d, f"aspect {k:g}, rotation 30, ellipse", results, cross_section="ellipse", order=512)
        )
    for rot in rotations:
        d = simulate(small, "lobes", ellipse(ASPECT, rot), rays_lobes, seed=22)
        sweeps[1][2].append(fit(d, f"aspect 0.7, rotation {rot:g}, circle", results))
        sweeps[1][3].append(
            fit(d, f"aspect 0.7, rotation {rot:g}, ellipse", results, cross_section="ellipse", order=512)
        )
    bias_figure(sweeps, os.path.join(FIGURES, "fit_shape_bias.png"))
    print("\nwrote docs/figures/fit_shape_scans.png, docs/figures/fit_shape_bias.png")


if __name__ == "__main__":
    main()
