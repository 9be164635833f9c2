"""Fit wall time, cold and warm, against scipy.optimize.least_squares on the same residuals.

For each size (about 1,000 to 20,000 samples of 3 channels: goniophotometer scans of a brown
hair from the model, 1 % noise, unknown scale), in one process:

- hairjax.fit with no initial guess (grid screening, 3 starts, LM): cold (first call:
  tracing + XLA compilation; the persistent compilation cache is NOT enabled here) and warm
  (median of repeats);
- hairjax.fit from a given start (starts=1), warm;
- scipy.optimize.least_squares (method "trf") from the same start on the same residuals
  (hairjax.fit_objective: the same layout, model and weights, jitted), with the Jacobian by
  finite differences ("2-point") and by JAX (jitted forward mode);

and prints the final costs (they must agree) and the ratios scipy / hairjax (warm, same
start). Targets: a warm fit under 1 s for 5,000 samples and >= 10x faster than scipy with
finite differences.

``--shapes SIZES`` also times fits of an elliptical fiber (the equal-area ellipse of aspect
0.7 at 30 degrees, model data at 1024 nodes): ``cross_section="ellipse"`` with no initial
guess and from a start, at orders 64 and 256, and ``cross_section="random"`` (data of the
randomly oriented ellipse) from a start at order 64.

    python experiments/benchmarks/bench_fit.py [--sizes 1000,2000,5000,10000,20000] [--repeats 3] [--shapes 1000]

Absolute times on a shared machine drift; compare the ratios taken in one process. The raw
figures and the machine are written to ``results/bench_fit.json`` (``_results.py``).
"""

import argparse
import math
import os
import statistics
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)

import scipy.optimize  # noqa: E402

import hairjax  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _results  # noqa: E402

TRUTH = hairjax.HairParams.from_degrees(
    eta=1.55, sigma_a=(0.545, 0.906, 1.781), beta_m=0.25, beta_n=0.3, alpha_deg=2.5
)
START = {
    "eta": 1.55 * 1.1,
    "sigma_a": [0.545 * 0.9, 0.906 * 1.1, 1.781 * 0.9],
    "beta_m": 0.25 * 1.1,
    "beta_n": 0.3 * 0.9,
    "alpha_deg": 2.5 * 1.1,
}


def geometry_for(n_samples):
    """Five light inclinations; 3 azimuthal scans (n_phi) and 2 plane scans (n_theta) each: ~15 n_phi + 10 n_theta."""
    n_phi = max(8, round(n_samples / 20))
    n_theta = max(4, round(n_samples / 40))
    return hairjax.scan_geometry(n_phi=n_phi, n_theta=n_theta)


def timed(f, repeats):
    out, ts = None, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t)
    return out, statistics.median(ts)


def bench_shapes(sizes, repeats):
    """Warm and cold times of elliptical fits (no init / from a start) and of the random orientation."""
    k = 0.7
    fixed = hairjax.Ellipse(k**-0.5, k**0.5, math.radians(30.0))
    random = hairjax.Ellipse(k**-0.5, k**0.5, None, orientations=64)
    start = {**START, "aspect": 0.75, "rotation_deg": 33.0}
    print(
        f"\n{'section':>8} {'samples':>8} {'order':>6} {'init':>6} {'cold s':>8} {'warm s':>8} {'steps':>6} "
        f"{'eta':>8} {'aspect':>7} {'rot deg':>8} {'chi2/dof':>9}"
    )
    for n in sizes:
        g = geometry_for(n)
        for name, section in (("ellipse", fixed), ("random", random)):
            data = hairjax.simulate(
                TRUTH,
                g,
                scale=2.0,
                noise_relative=0.01,
                aperture_deg=0.0,
                seed=1,
                order=1024,
                cross_section=section,
            )
            random_start = {key: v for key, v in start.items() if key != "rotation_deg"}
            runs = [(64, None), (64, start), (256, start)] if name == "ellipse" else [(64, random_start)]
            for order, init in runs:
                kw = dict(cross_section=name, order=order, **({} if init is None else {"starts": 1}))
                t = time.perf_counter()
                hairjax.fit(data, init, **kw)
                t_cold = time.perf_counter() - t
                r, t_warm = timed(lambda: hairjax.fit(data, init, **kw), repeats)
                rot = float("nan") if r.rotation is None else math.degrees(r.rotation)
                print(
                    f"{name:>8} {data.num_samples:>8d} {order:>6d} {'none' if init is None else 'start':>6} {t_cold:>8.2f} "
                    f"{t_warm:>8.3f} {r.steps:>6d} {float(r.params.eta):>8.4f} {r.aspect:>7.4f} {rot:>8.2f} "
                    f"{r.chi2_per_dof:>9.3g}",
                    flush=True,
                )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="1000,2000,5000,10000,20000")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--shapes", default="", help="sizes of the elliptical-fiber timings (default: none)")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s]
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64")
    head = (
        f"{'samples':>8} {'cold s':>8} {'warm s':>8} {'start s':>8} {'scipyFD s':>10} {'scipyJAX s':>10} "
        f"{'FD/hj':>7} {'JAX/hj':>7} {'nfev FD':>8} {'cost hj':>12} {'cost FD':>12} {'cost JAX':>12}"
    )
    print(head)
    record = {"repeats": args.repeats, "sizes": []}
    for n in sizes:
        g = geometry_for(n)
        data = hairjax.simulate(TRUTH, g, scale=2.0, noise_relative=0.01, aperture_deg=0.0, seed=1)
        t = time.perf_counter()
        hairjax.fit(data)
        t_cold = time.perf_counter() - t
        warm, t_warm = timed(lambda: hairjax.fit(data), args.repeats)
        hairjax.fit(data, START, starts=1)  # compile the from-a-start variant
        start_fit, t_start = timed(lambda: hairjax.fit(data, START, starts=1), args.repeats)
        obj = hairjax.fit_objective(data, START, starts=1)
        obj.residual(obj.z0), obj.jacobian(obj.z0)  # compile both
        fd, t_fd = timed(
            lambda: scipy.optimize.least_squares(obj.residual, obj.z0, jac="2-point", method="trf"),
            max(1, args.repeats // 2),
        )
        jx, t_jx = timed(
            lambda: scipy.optimize.least_squares(obj.residual, obj.z0, jac=obj.jacobian, method="trf"),
            max(1, args.repeats // 2),
        )
        print(
            f"{data.num_samples:>8d} {t_cold:>8.2f} {t_warm:>8.3f} {t_start:>8.3f} {t_fd:>10.3f} {t_jx:>10.3f} "
            f"{t_fd / t_start:>7.1f} {t_jx / t_start:>7.1f} {fd.nfev:>8d} {start_fit.cost:>12.6f} {fd.cost:>12.6f} "
            f"{jx.cost:>12.6f}",
            flush=True,
        )
        record["sizes"].append(
            {
                "samples": data.num_samples,
                "cold_s": t_cold,
                "warm_s": t_warm,
                "from_start_s": t_start,
                "scipy_fd_s": t_fd,
                "scipy_jax_jacobian_s": t_jx,
                "scipy_fd_nfev": fd.nfev,
                "cost_hairjax": start_fit.cost,
                "cost_scipy_fd": fd.cost,
                "cost_scipy_jax": jx.cost,
                "cost_no_init": warm.cost,
            }
        )
        for name, c in (("scipy FD", fd.cost), ("scipy JAX", jx.cost)):
            if not math.isclose(c, start_fit.cost, rel_tol=1e-6, abs_tol=1e-6):
                print(f"    note: {name} ended at cost {c:.9g}, hairjax at {start_fit.cost:.9g}")
        if abs(warm.cost - start_fit.cost) > 1e-6 * start_fit.cost:
            print(f"    note: no-init fit cost {warm.cost:.9g} vs from-start {start_fit.cost:.9g}")
    print(
        "\ncold: first hairjax.fit call in the process (tracing + compilation + run); warm: median of "
        f"{args.repeats}; start: from the same start as scipy, starts=1; ratios are scipy time / 'start' time."
    )
    if args.shapes:
        bench_shapes([int(s) for s in args.shapes.split(",")], args.repeats)
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
