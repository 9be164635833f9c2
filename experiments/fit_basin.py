"""The fit's convergence basin: single-start fits from grids of initial guesses.

Data. A brown hair (eumelanin 1.3, pbrt's "brown": sigma_a = 1.3 (0.419, 0.697, 1.37) =
(0.545, 0.906, 1.781) per unit radius), eta 1.55, beta_m 0.3, beta_n 0.3, tilt 2 deg,
calibration scale 2.5, seen by the demo's goniophotometer scans (``hairjax.scan_geometry()``
defaults: 5 light inclinations, on/near-cone azimuthal scans and incidence-plane scans, 1930
samples x 3 channels), ``source="model"``, seed 7, and a point detector (``aperture_deg=0``),
so that the fitted model is the model the data came from and the global minimum sits at the
truth to within the noise (standard errors ~1e-4). Two noise models, with the stated sigma:
``rel``, 1 % relative noise only (``simulate``'s default, as in docs/fitting.md and the tests:
readings 1e-8 of the peak weigh as much, relatively, as the peak) and ``floor``, 1 % relative
plus 0.1 % of the channel peak additive (a detector floor; also the weighting ``fit`` assumes
for data without sigma).

Starts. Every start is a single start from the given guess: ``hairjax.fit(problem, init,
starts=1)`` (with ``init`` given, ``starts - 1`` grid-screen points are added to it, so
``starts=1`` leaves the user's guess alone: stage 1 on the 1024-sample subsample with 32
nodes and 100x looser tolerances, then stage 2 on all the data), and, for comparison, the
solver alone, ``hairjax.fit_solve(problem, init, rtol=1e-5, atol=1e-7)`` (LM on all the data
from the guess, nearly undamped first steps; the tolerances are set to ``fit``'s). The scale
is never given: both solve it linearly at the start. Slices (other parameters at the truth):

  A  eta_0 in [1.2, 2.2]     x beta_m_0 in [0.05, 0.9]
  B  beta_n_0 in [0.05, 0.9] x sigma_a factor in [0.1, 10] (log; all three channels scaled)
  C  eta_0 in [1.2, 2.2]     x alpha_0 in [-6, 10] deg

Classes. *truth*: |eta - 1.55| < 0.01 and every other parameter (sigma_a per channel,
beta_m, beta_n, scale) within 5 % of the truth and the tilt within 0.1 deg (5 % of 2 deg).
These are ~100 standard errors at the global minimum (eta 1.0e-4, sigma_a 3e-4 relative,
beta 1e-5..1.5e-4, tilt 0.0012 deg), far above the noise and the termination tolerance but
below the distance to every other end point found (the nearest, an opaque-channel plateau,
has one sigma_a > 3x the truth), so "truth" means "the global minimum" (the script also
prints how far apart the truth-class answers are, in standard errors: ~1e-5).
*elsewhere*: finite, the solver reports success, but not at the truth: a local minimum, a
plateau or a boundary where LM's convergence test is met (its cost is reported against the
cost of the global minimum). *failed*: a non-finite answer or
the solver did not report success (max steps, divergence). Costs are recomputed for every
answer with the public ``bcsdf_far`` (order 64, as the fit), 1/2 sum ((model - value) / sigma)^2.

Also: the library default, ``hairjax.fit(problem)`` (grid screen + 3 starts), on the same data.

Also the linearly solved start scale along slice A's beta_m_0 axis (the mechanism of that
slice's edge). Writes ``docs/figures/stability_fit_basin.png`` and ``docs/figures/stability_fit_basin.md``
(or into ``--outdir``) and prints the table::

    python experiments/fit_basin.py --quick    # 5 x 5 grids
    python experiments/fit_basin.py            # 9 x 9 grids
"""

import argparse
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import hairjax  # noqa: E402

ROOT = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
FIG = os.path.join(ROOT, "docs", "figures")

SIGMA_TRUE = np.asarray(hairjax.sigma_a_from_melanin(1.3), dtype=float)
TRUE = dict(eta=1.55, sigma_a=SIGMA_TRUE, beta_m=0.3, beta_n=0.3, alpha_deg=2.0)
SCALE = 2.5
SEED = 7
NOISE = 0.01
# noise model -> (description, additive noise as a fraction of the channel's peak)
NOISE_MODELS = {
    "rel": ("1 % relative noise only (simulate's default, noise_additive=0)", 0.0),
    "floor": ("1 % relative + 0.1 % of the channel peak additive (noise_additive=1e-3)", 1e-3),
}
TOL_ETA = 0.01  # absolute
TOL_REL = 0.05  # sigma_a, beta_m, beta_n, scale, tilt (5 % of 2 deg = 0.1 deg)
CLASSES = ("truth", "elsewhere", "failed")
COLORS = {"truth": "#4daf4a", "elsewhere": "#ff7f00", "failed": "#e41a1c"}

# slice -> (x name, x range, x log?, y name, y range, y log?)
SLICES = {
    "A": ("eta", (1.2, 2.2), False, "beta_m", (0.05, 0.9), False),
    "B": ("beta_n", (0.05, 0.9), False, "sigma_factor", (0.1, 10.0), True),
    "C": ("eta", (1.2, 2.2), False, "alpha_deg", (-6.0, 10.0), False),
}
LABEL = {
    "eta": "eta_0",
    "beta_m": "beta_m_0",
    "beta_n": "beta_n_0",
    "sigma_factor": "sigma_a_0 / sigma_a (true)",
    "alpha_deg": "alpha_0 (deg)",
}
TRUE_AXIS = {"eta": 1.55, "beta_m": 0.3, "beta_n": 0.3, "sigma_factor": 1.0, "alpha_deg": 2.0}
METHODS = {
    "fit": "hairjax.fit(problem, init, starts=1)",
    "fit_solve": "hairjax.fit_solve(problem, init, rtol=1e-5, atol=1e-7)",
}


def truth_params():
    return hairjax.HairParams.from_degrees(
        **{k: (tuple(v) if k == "sigma_a" else v) for k, v in TRUE.items()}
    )


def make_data(noise_additive):
    geometry = hairjax.scan_geometry()
    return hairjax.simulate(
        truth_params(),
        geometry,
        source="model",
        scale=SCALE,
        noise_relative=NOISE,
        noise_additive=noise_additive,
        aperture_deg=0.0,
        seed=SEED,
    )


def axis_values(lo, hi, n, log):
    return np.geomspace(lo, hi, n) if log else np.linspace(lo, hi, n)


def init_for(xname, x, yname, y):
    init = {
        "eta": TRUE["eta"],
        "sigma_a": SIGMA_TRUE.copy(),
        "beta_m": TRUE["beta_m"],
        "beta_n": TRUE["beta_n"],
        "alpha_deg": TRUE["alpha_deg"],
    }
    for name, v in ((xname, x), (yname, y)):
        if name == "sigma_factor":
            init["sigma_a"] = SIGMA_TRUE * v
        else:
            init[name] = float(v)
    return init


def make_cost(data):
    """1/2 sum ((scale bcsdf_far - value) / sigma)^2 with the public model (jitted once)."""
    wo, wi = jnp.asarray(data.wo), jnp.asarray(data.wi)
    value, sigma = jnp.asarray(data.value), jnp.asarray(data.sigma)

    @jax.jit
    def cost(eta, sigma_a, beta_m, beta_n, alpha, scale):
        p = hairjax.HairParams(eta, sigma_a, beta_m, beta_n, alpha)
        r = (scale * hairjax.bcsdf_far(p, wo, wi, order=64) - value) / sigma
        return 0.5 * jnp.sum(r * r)

    @jax.jit
    def best_scale(eta, sigma_a, beta_m, beta_n, alpha):
        """The weighted least-squares scale for fixed parameters (what the fit starts from)."""
        m = hairjax.bcsdf_far(hairjax.HairParams(eta, sigma_a, beta_m, beta_n, alpha), wo, wi, order=64)
        w2 = 1.0 / sigma**2
        return jnp.sum(w2 * m * value) / jnp.sum(w2 * m * m)

    args = lambda a: (a["eta"], jnp.asarray(a["sigma_a"]), a["beta_m"], a["beta_n"], a["alpha"])  # noqa: E731
    return (lambda a: float(cost(*args(a), a["scale"]))), (lambda a: float(best_scale(*args(a))))


def answer_from_fit(r):
    a = {
        "eta": float(r.params.eta),
        "sigma_a": np.asarray(r.params.sigma_a, float),
        "beta_m": float(r.params.beta_m),
        "beta_n": float(r.params.beta_n),
        "alpha": float(r.params.alpha),
        "scale": float(r.scale),
    }
    a["steps"] = int(r.starts[0][1]) + int(r.steps)  # stage 1 (subsample) + stage 2 (all data)
    a["result"] = r.result
    a["success"] = bool(r.converged)
    a["trustworthy"] = bool(r.trustworthy)
    a["lib_cost"] = float(r.cost)
    return a


RESULT_NAMES = {
    0: "successful",
    1: "max_steps_reached",
    2: "singular",
    3: "breakdown",
    4: "stagnation",
    5: "conlim",
    6: "nonfinite_input",
    7: "nonlinear_max_steps_reached",
    8: "nonlinear_divergence",
    9: "nonfinite",
}


def answer_from_solve(o, names=RESULT_NAMES):
    o = jax.device_get(o)
    a = {
        "eta": float(o["eta"]),
        "sigma_a": np.asarray(o["sigma_a"], float),
        "beta_m": float(o["beta_m"]),
        "beta_n": float(o["beta_n"]),
        "alpha": float(o["alpha"]),
        "scale": float(o["scale"]),
    }
    a["steps"] = int(o["steps"])
    a["result"] = names.get(int(o["result"]), str(int(o["result"])))
    a["success"] = int(o["result"]) == 0
    a["trustworthy"] = None
    a["lib_cost"] = None
    return a


def finite(a):
    return all(
        np.all(np.isfinite(np.asarray(a[k], float)))
        for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha", "scale")
    )


def at_truth(a):
    rel = lambda v, t: np.abs(np.asarray(v, float) / t - 1.0)  # noqa: E731
    return bool(
        abs(a["eta"] - TRUE["eta"]) < TOL_ETA
        and np.all(rel(a["sigma_a"], SIGMA_TRUE) < TOL_REL)
        and rel(a["beta_m"], TRUE["beta_m"]) < TOL_REL
        and rel(a["beta_n"], TRUE["beta_n"]) < TOL_REL
        and rel(a["scale"], SCALE) < TOL_REL
        and abs(math.degrees(a["alpha"]) - TRUE["alpha_deg"]) < TOL_REL * TRUE["alpha_deg"]
    )


def classify(a):
    if not (finite(a) and math.isfinite(a["cost"])):
        return "failed"
    if at_truth(a):
        return "truth"
    return "elsewhere" if a["success"] else "failed"


def describe(a):
    ratio = ", ".join(f"{x:.3g}" for x in np.asarray(a["sigma_a"]) / SIGMA_TRUE)
    return (
        f"eta {a['eta']:.4g}, sigma_a / true ({ratio}), beta_m {a['beta_m']:.3g}, "
        f"beta_n {a['beta_n']:.3g}, alpha {math.degrees(a['alpha']):.3g} deg, scale {a['scale']:.3g}"
    )


def end_state(a):
    """A name for where a start that missed the truth ended (for the summary)."""
    if not finite(a):
        return "non-finite"
    if a["eta"] < 1.01:
        return "eta -> 1 (no refraction)"
    if a["eta"] > 100:
        return "eta -> infinity (a mirror)"
    opaque = [c for c, x in zip("rgb", np.asarray(a["sigma_a"]) / SIGMA_TRUE) if x > 3]
    if opaque:
        return f"sigma_a[{','.join(opaque)}] > 3x truth (channel opaque: TT, TRT absorbed)"
    return f"other ({describe(a)})"


def fmt_init(xname, x, yname, y):
    f = lambda n, v: f"{LABEL[n].split(' ')[0]} {v:.3g}"  # noqa: E731
    return f"{f(xname, x)}, {f(yname, y)}"


def run_dataset(key, n, t_start):
    """All slices and methods on one data set; returns its summary and results."""
    data = make_data(NOISE_MODELS[key][1])
    problem = hairjax.fit_problem(data)
    cost_of, start_scale = make_cost(data)
    print(
        f"[{key}] {NOISE_MODELS[key][0]}: {data.num_samples} samples x {data.value.shape[1]} channels, seed {SEED}"
    )

    # The library default on the same data (grid screen + multi-start); the second call is warm.
    t = time.perf_counter()
    default = hairjax.fit(problem)
    t_first = time.perf_counter() - t
    t = time.perf_counter()
    default = hairjax.fit(problem)
    t_warm = time.perf_counter() - t
    d_ans = answer_from_fit(default)
    d_ans["cost"] = cost_of(d_ans)
    truth_ans = {
        "eta": TRUE["eta"],
        "sigma_a": SIGMA_TRUE,
        "beta_m": TRUE["beta_m"],
        "beta_n": TRUE["beta_n"],
        "alpha": math.radians(TRUE["alpha_deg"]),
        "scale": SCALE,
    }
    info = {
        "key": key,
        "data": data,
        "default": default,
        "d_ans": d_ans,
        "d_ok": at_truth(d_ans),
        "best_cost": d_ans["cost"],
        "true_cost": cost_of(truth_ans),
        "t_first": t_first,
        "t_warm": t_warm,
    }
    print(
        f"[{key}] default fit: {'reaches' if info['d_ok'] else 'does NOT reach'} the truth; {describe(d_ans)}; cost "
        f"{info['best_cost']:.6g} (at the true parameters {info['true_cost']:.6g}); converged {default.converged}, "
        f"trustworthy {default.trustworthy}; {t_warm:.2f} s warm ({t_first:.1f} s first call)"
    )
    # The scale the fit starts from (solved linearly) along slice A's beta_m_0 axis, eta_0 at the truth.
    info["start_scales"] = [
        (float(b), start_scale({**truth_ans, "beta_m": float(b)}))
        for b in axis_values(*SLICES["A"][4], n, False)
    ]

    results, t_methods = {}, {}
    for method in METHODS:
        t_m = time.perf_counter()
        for sl, (xn, xr, xlog, yn, yr, ylog) in SLICES.items():
            xs, ys = axis_values(*xr, n, xlog), axis_values(*yr, n, ylog)
            grid = np.empty((n, n), dtype=object)  # [iy, ix]
            for iy, y in enumerate(ys):
                for ix, x in enumerate(xs):
                    init = init_for(xn, x, yn, y)
                    t = time.perf_counter()
                    if method == "fit":
                        a = answer_from_fit(hairjax.fit(problem, init, starts=1))
                    else:
                        a = answer_from_solve(hairjax.fit_solve(problem, init, rtol=1e-5, atol=1e-7))
                    a["seconds"] = time.perf_counter() - t
                    a["cost"] = cost_of(a) if finite(a) else float("nan")
                    a["cls"] = classify(a)
                    a["init"] = (float(x), float(y))
                    grid[iy, ix] = a
            results[(key, method, sl)] = {"xs": xs, "ys": ys, "grid": grid}
            print(f"  [{key}] {method} slice {sl}: done ({time.perf_counter() - t_start:.0f} s so far)")
        t_methods[method] = time.perf_counter() - t_m
    info["t_methods"] = t_methods

    # Consistency: the library's own cost equals the recomputed one; truth answers are one minimum.
    all_ans = [a for v in results.values() for a in v["grid"].ravel()]
    lib = [
        (a["lib_cost"], a["cost"]) for a in all_ans if a["lib_cost"] is not None and math.isfinite(a["cost"])
    ]
    info["cost_dev"] = max(abs(lc / c - 1) for lc, c in lib) if lib else float("nan")
    se = default.stderr
    spread = 0.0
    for a in all_ans:
        if a["cls"] == "truth":
            for k in ("eta", "beta_m", "beta_n", "alpha", "scale"):
                spread = max(spread, abs(a[k] - d_ans[k]) / float(se[k]))
            spread = max(
                spread, float(np.max(np.abs(a["sigma_a"] - d_ans["sigma_a"]) / np.asarray(se["sigma_a"])))
            )
    info["spread"] = spread
    return info, results


def make_table(n, infos, results, total):
    lines = [
        f"Fit convergence basin ({n} x {n} grids per slice; `python experiments/fit_basin.py"
        f"{' --quick' if n == 5 else ''}`).",
        "",
    ]
    d0 = infos[0]["data"]
    lines.append(
        f"Data: brown hair (eta 1.55, sigma_a = sigma_a_from_melanin(1.3) = "
        f"({', '.join(f'{s:.3f}' for s in SIGMA_TRUE)}), beta_m 0.3, beta_n 0.3, alpha 2 deg, scale 2.5), "
        f"scan_geometry() defaults ({d0.num_samples} samples x 3 channels, {d0.num_samples * 3} readings), "
        f"model data, seed {SEED}, point detector; two noise models:"
    )
    lines.append("")
    for info in infos:
        key = info["key"]
        lines.append(
            f"- `{key}`: {NOISE_MODELS[key][0]}; cost of the global minimum {info['best_cost']:.1f} (at the true "
            f"parameters {info['true_cost']:.1f})."
        )
    lines.append("")
    lines.append(
        f"Truth: |d eta| < {TOL_ETA}, every other parameter within {TOL_REL:.0%} (tilt within 0.1 deg). "
        "Elsewhere: finite, solver reports success, not at the truth. Failed: non-finite or the solver did "
        "not report success. d cost: against the global minimum. Other parameters start at the truth; "
        "the scale is solved linearly at the start."
    )
    lines.append("")
    lines.append(
        "| noise | method | slice (x by y) | truth | elsewhere | failed | median steps (all / truth) | worst start -> end |"
    )
    lines.append("|---|---|---|---|---|---|---|---|")
    best = {info["key"]: info["best_cost"] for info in infos}
    for (key, method, sl), v in results.items():
        xn, _, _, yn, _, _ = SLICES[sl]
        g = v["grid"].ravel()
        frac = {c: sum(a["cls"] == c for a in g) / g.size for c in CLASSES}
        steps_all = np.median([a["steps"] for a in g])
        st = [a["steps"] for a in g if a["cls"] == "truth"]
        steps_truth = f"{np.median(st):.0f}" if st else "-"
        worst = max(
            g, key=lambda a: (CLASSES.index(a["cls"]), a["cost"] if math.isfinite(a["cost"]) else math.inf)
        )
        dc = worst["cost"] - best[key]
        dcs = f"d cost {dc:+.3g}" if math.isfinite(dc) else "cost non-finite"
        worst_s = (
            f"({fmt_init(xn, worst['init'][0], yn, worst['init'][1])}) -> {worst['cls']}: {describe(worst)}; "
            f"{dcs}; {worst['result']}, {worst['steps']} steps"
        )
        if worst["trustworthy"] is not None:
            worst_s += f"; converged {worst['success']}, trustworthy {worst['trustworthy']}"
        lines.append(
            f"| `{key}` | `{method}` | {sl}: {LABEL[xn].split(' ')[0]} x {LABEL[yn].split(' ')[0]} | "
            f"{frac['truth']:.0%} | {frac['elsewhere']:.0%} | {frac['failed']:.0%} | "
            f"{steps_all:.0f} / {steps_truth} | {worst_s} |"
        )
    lines.append("")
    lines.append("Where the starts that missed the truth ended (count over all slices):")
    lines.append("")
    lines.append("| noise | method | end state | elsewhere | failed | d cost |")
    lines.append("|---|---|---|---|---|---|")
    for info in infos:
        key = info["key"]
        for method in METHODS:
            groups = {}
            for (k, m, _), v in results.items():
                if (k, m) == (key, method):
                    for a in v["grid"].ravel():
                        if a["cls"] != "truth":
                            groups.setdefault(end_state(a), []).append(a)
            if not groups:
                lines.append(f"| `{key}` | `{method}` | (none: every start reached the truth) | 0 | 0 | - |")
            for name, grp in sorted(groups.items(), key=lambda kv: -len(kv[1])):
                dcs = [a["cost"] - best[key] for a in grp if math.isfinite(a["cost"])]
                rng = f"{min(dcs):.3g} to {max(dcs):.3g}" if dcs else "-"
                lines.append(
                    f"| `{key}` | `{method}` | {name} | {sum(a['cls'] == 'elsewhere' for a in grp)} | "
                    f"{sum(a['cls'] == 'failed' for a in grp)} | {rng} |"
                )
    lines.append("")
    for info in infos:
        key, default, d_ans = info["key"], info["default"], info["d_ans"]
        wrong = [
            a
            for (k, m, _), v in results.items()
            if (k, m) == (key, "fit")
            for a in v["grid"].ravel()
            if a["cls"] != "truth"
        ]
        flagged = sum((not a["success"]) or (not a["trustworthy"]) for a in wrong)
        scales = ", ".join(f"{b:.3g}: {s:.2g}" for b, s in info["start_scales"])
        lines.append(
            f"- `{key}`: library default `hairjax.fit(problem)` (grid screen + 3 starts) "
            f"{'reaches the truth' if info['d_ok'] else 'does NOT reach the truth'} ({describe(d_ans)}; "
            f"converged {default.converged}, trustworthy {default.trustworthy}; {info['t_warm']:.2f} s warm). "
            f"`fit` answers not at the truth: {len(wrong)}, flagged by the library (converged False or "
            f"trustworthy False): {flagged}. Truth-class answers agree with the default fit to "
            f"{info['spread']:.2g} standard errors (one minimum); the library's cost equals the recomputed "
            f"one to {info['cost_dev']:.1e}. Start scale (solved linearly, true 2.5) by beta_m_0 at the "
            f"other true values: {scales}."
        )
    per = ", ".join(
        f"`{m}` {sum(i['t_methods'][m] for i in infos) / (len(infos) * len(SLICES) * n * n):.2f} s"
        for m in METHODS
    )
    lines.append("")
    lines.append(
        f"Time: {total:.0f} s in all on this 2-core CPU VM (shared); mean per start {per} (the first call "
        "of each includes compilation)."
    )
    return "\n".join(lines)


def run(n, outdir, json_path=None):
    t_start = time.perf_counter()
    infos, results = [], {}
    for key in NOISE_MODELS:
        info, res = run_dataset(key, n, t_start)
        infos.append(info)
        results.update(res)
    table = make_table(n, infos, results, time.perf_counter() - t_start)
    print()
    print(table)
    os.makedirs(outdir, exist_ok=True)
    md = os.path.join(outdir, "stability_fit_basin.md")
    with open(md, "w") as f:
        f.write(table + "\n")
    png = os.path.join(outdir, "stability_fit_basin.png")
    plot(results, png, f"{n} x {n}")
    print(f"\nwrote {png} and {md}")
    if json_path:
        import json

        rows = []
        for (key, method, sl), v in results.items():
            for a in v["grid"].ravel():
                rows.append(
                    {
                        "noise": key,
                        "method": method,
                        "slice": sl,
                        "init": list(a["init"]),
                        "class": a["cls"],
                        "eta": a["eta"],
                        "sigma_a": [float(x) for x in a["sigma_a"]],
                        "beta_m": a["beta_m"],
                        "beta_n": a["beta_n"],
                        "alpha_deg": math.degrees(a["alpha"]),
                        "scale": a["scale"],
                        "cost": a["cost"],
                        "steps": a["steps"],
                        "result": a["result"],
                        "trustworthy": a["trustworthy"],
                        "seconds": a["seconds"],
                    }
                )
        best = {i["key"]: {"best_cost": i["best_cost"], "true_cost": i["true_cost"]} for i in infos}
        with open(json_path, "w") as f:
            json.dump({"costs": best, "starts": rows}, f, indent=1)
        print(f"wrote {json_path}")


def _edges(v, log):
    if log:
        lv = np.log(v)
        mid = 0.5 * (lv[1:] + lv[:-1])
        return np.exp(np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]]))
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def plot(results, path, mode):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    cmap = ListedColormap([COLORS[c] for c in CLASSES])
    rows = [(k, m) for k in NOISE_MODELS for m in METHODS]
    slices = list(SLICES)
    fig, axes = plt.subplots(
        len(rows), len(slices), figsize=(4.6 * len(slices), 3.7 * len(rows) + 0.8), squeeze=False
    )
    for i, (k, m) in enumerate(rows):
        for j, sl in enumerate(slices):
            ax = axes[i, j]
            xn, _, xlog, yn, _, ylog = SLICES[sl]
            v = results[(k, m, sl)]
            xs, ys, g = v["xs"], v["ys"], v["grid"]
            code = np.vectorize(lambda a: CLASSES.index(a["cls"]))(g).astype(float)
            ax.pcolormesh(
                _edges(xs, xlog),
                _edges(ys, ylog),
                code,
                cmap=cmap,
                vmin=-0.5,
                vmax=2.5,
                edgecolors="w",
                linewidth=0.5,
            )
            fs = 7 if len(xs) <= 5 else 5.5
            for iy, y in enumerate(ys):
                for ix, x in enumerate(xs):
                    ax.text(x, y, str(g[iy, ix]["steps"]), ha="center", va="center", fontsize=fs, color="k")
            ax.plot(TRUE_AXIS[xn], TRUE_AXIS[yn], marker="*", ms=14, mfc="w", mec="k", mew=1.0, ls="none")
            if xlog:
                ax.set_xscale("log")
            if ylog:
                ax.set_yscale("log")
            ax.set_xlabel(LABEL[xn])
            ax.set_ylabel(LABEL[yn])
            ax.set_title(f"{m}, noise {k}, slice {sl}", fontsize=9)
    handles = [
        Patch(
            color=COLORS[c],
            label={
                "truth": "converged to the truth",
                "elsewhere": "converged elsewhere (local minimum, plateau)",
                "failed": "failed (not converged / non-finite)",
            }[c],
        )
        for c in CLASSES
    ]
    handles.append(plt.Line2D([], [], marker="*", ms=12, mfc="w", mec="k", ls="none", label="truth"))
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(
        f"Fit convergence basin: single starts from a grid of initial guesses ({mode}); number = solver steps; "
        "other parameters start at the truth\nnoise rel: 1 % relative; floor: 1 % relative + 0.1 % of the "
        "channel peak",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.025, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 x 5 grids (default 9 x 9)")
    ap.add_argument(
        "--outdir", default=FIG, help="where to write the figure and the table (default docs/figures)"
    )
    ap.add_argument("--json", default=None, help="also write every start and its end to this JSON file")
    args = ap.parse_args()
    run(5 if args.quick else 9, args.outdir, args.json)


if __name__ == "__main__":
    main()
