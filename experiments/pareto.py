"""Speed against accuracy: every method variant, error vs time, with the Pareto front.

Error: |f - f_ref| / max(|f_ref|, 1e-3) over channels, probe pairs and parameter sets
(max and median reported; the plot uses the max). For the circle f_ref is the converged model
(:mod:`hairjax.converged`: explicit lobes until the paths left carry 1e-8 of the light, exact
Bessel, float64, the far field on the 256 x 16-node reference rule), so the error of every
variant includes that of its model, the residual lobe's shape above all (docs/models.md, "The
converged model").
Time: ns per evaluation of the jitted variant on 2^15 random pairs (median of 3), this
machine, default XLA flags.

Parameter sets (fixed, documented in docs/performance.md): eta = 1.55, alpha = 2 deg,
sigma_a = c_eu (0.419, 0.697, 1.37) with c_eu = 0.3 (blond), 1.3 (brown), 8 (black), each with
smooth (beta_m, beta_n) = (0.1, 0.2) and rough (0.5, 0.6) fibers: 6 sets.
Directions: 512 pairs uniform on the sphere (seed 0), h uniform in [-1, 1] for the near field.

Elliptical section: the equal-area ellipse of aspect 0.7 at 30 deg, every variant scored
against that ellipse's own reference (far field ``azimuthal="reference"``, near field the exact
trace, both float64), including the circle of equal area and Marschner 2003's eta* root sum
as cheaper stand-ins for it.

Writes docs/figures/pareto_far.png, pareto_near.png, pareto_far_ellipse.png,
pareto_near_ellipse.png and pareto_table.md, and the raw figures with the machine to
experiments/benchmarks/results/pareto.json. Run::

    python experiments/pareto.py
"""

import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import hairjax  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
FIG = os.path.join(ROOT, "docs", "figures")
sys.path.insert(0, os.path.join(ROOT, "experiments", "benchmarks"))
import _results  # noqa: E402

FLOOR = 1e-3
EU = np.array([0.419, 0.697, 1.37])
PARAM_SETS = {
    f"{colour} {rough}": dict(eta=1.55, sigma_a=c * EU, beta_m=bm, beta_n=bn, alpha=math.radians(2.0))
    for colour, c in (("blond", 0.3), ("brown", 1.3), ("black", 8.0))
    for rough, (bm, bn) in (("smooth", (0.1, 0.2)), ("rough", (0.5, 0.6)))
}


def far_variants():
    v = {}
    for order in (4, 8, 16, 32, 64, 128):
        for dt in ("float32", "float64"):
            v[f"quadrature {order} {dt}"] = (dict(order=order), dt)
    for p in (1, 2, 4, 8, 16):
        v[f"quadrature 64 p_max={p}"] = (dict(order=64, p_max=p), "float64")
    for order in (64, 128):  # the model's error removed: where the front goes below 1e-2
        for p in (8, 12):
            v[f"quadrature {order} p_max={p} float32"] = (dict(order=order, p_max=p), "float32")
    v["default p_max=8 float32"] = (dict(p_max=8), "float32")
    v["reference rule (p_max=3)"] = (dict(azimuthal="reference"), "float64")
    v["quadrature 64 no residual"] = (dict(order=64, residual=False), "float64")
    for b in ("pbrt", "mitsuba", "gaussian"):
        v[f"quadrature 64 M_p {b}"] = (dict(order=64, longitudinal=b), "float64")
    v["quadrature 64 gaussian detector"] = (dict(order=64, detector="gaussian"), "float64")
    for dt in ("float32", "float64"):
        v[f"default (rule from beta_n) {dt}"] = ({}, dt)
    for k in (64, 128, 256):
        v[f"panels {k} float64"] = (dict(azimuthal="panels", order=k), "float64")
    v["marschner (exact roots)"] = (dict(azimuthal="marschner"), "float64")
    v["marschner cubic"] = (dict(azimuthal="marschner_cubic"), "float64")
    v["marschner float32"] = (dict(azimuthal="marschner"), "float32")
    return v


ASPECT, ROTATION = 0.7, math.radians(30.0)
ELLIPSE = hairjax.Ellipse(ASPECT**-0.5, ASPECT**0.5, ROTATION)


def far_ellipse_variants():
    """The equal-area ellipse (aspect 0.7 at 30 deg), against its own reference; and what the
    cheaper models of it cost: the circle of equal area, Marschner 2003's eta* root sum."""
    v = {}
    for order in (16, 32, 64, 128, 256, 512):
        for dt in ("float32", "float64"):
            v[f"ellipse quadrature {order} {dt}"] = (dict(order=order, cross_section=ELLIPSE), dt)
    for dt in ("float32", "float64"):
        v[f"ellipse default (rule from beta_n) {dt}"] = (dict(cross_section=ELLIPSE), dt)
    for k in (128, 256, 512):
        v[f"ellipse panels {k} float64"] = (
            dict(azimuthal="panels", order=k, cross_section=ELLIPSE),
            "float64",
        )
    v["circle of equal area, quadrature 64"] = (dict(order=64), "float64")
    v["marschner eta* (exact roots)"] = (dict(azimuthal="marschner", cross_section=ELLIPSE), "float64")
    return v


def near_ellipse_variants():
    v = {}
    for dt in ("float32", "float64"):
        v[f"ellipse exact {dt}"] = (dict(cross_section=ELLIPSE), dt)
        v[f"circle of equal area {dt}"] = ({}, dt)
    return v


def near_variants():
    v = {}
    for dt in ("float32", "float64"):
        for b in ("exact", "pbrt", "mitsuba", "gaussian"):
            v[f"M_p {b} {dt}"] = (dict(longitudinal=b), dt)
        for p in (1, 2, 4, 8, 12, 16):
            v[f"p_max={p} {dt}"] = (dict(p_max=p), dt)
        v[f"no residual {dt}"] = (dict(residual=False), dt)
        v[f"gaussian detector {dt}"] = (dict(detector="gaussian"), dt)
    return v


def pairs(n, seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return w[0], w[1], rng.uniform(-1, 1, n)


def params(d, dt):
    return hairjax.HairParams(
        *(jnp.asarray(d[k], dt) for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha"))
    )


def fn_for(field, kw):
    if field == "far":
        return jax.jit(lambda p, a, b, c: hairjax.bcsdf_far(p, a, b, **kw))
    return jax.jit(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c, **kw))


def measure(field, variants, section=None):
    """Error against the reference of ``section`` (None: the circle) and time of every variant."""
    wo, wi, h = pairs(512, 0)
    if section is None:
        converged = hairjax.converged.bcsdf_far if field == "far" else hairjax.converged.bcsdf
        ref_fn = jax.jit(lambda p, a, b, c: converged(p, a, b) if field == "far" else converged(p, a, b, c))
    else:
        ref_kw = dict(azimuthal="reference") if field == "far" else {}
        ref_fn = fn_for(field, dict(ref_kw, cross_section=section))
    refs = {
        k: np.asarray(ref_fn(params(d, jnp.float64), jnp.asarray(wo), jnp.asarray(wi), jnp.asarray(h)))
        for k, d in PARAM_SETS.items()
    }
    two, twi, th = pairs(1 << 15, 1)
    rows = []
    for name, (kw, dt) in variants.items():
        f = fn_for(field, kw)
        errs = []
        for k, d in PARAM_SETS.items():
            v = np.asarray(f(params(d, dt), *(jnp.asarray(x, dt) for x in (wo, wi, h))), np.float64)
            e = np.abs(v - refs[k]) / np.maximum(np.abs(refs[k]), FLOOR)
            errs.append(np.where(np.isfinite(v), e, np.inf))
        errs = np.concatenate([e.ravel() for e in errs])
        args = (params(PARAM_SETS["brown smooth"], dt), *(jnp.asarray(x, dt) for x in (two, twi, th)))
        f(*args).block_until_ready()
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            f(*args).block_until_ready()
            ts.append(time.perf_counter() - t0)
        ns = float(np.median(ts)) / len(two) * 1e9
        rows.append((name, float(np.max(errs)), float(np.median(errs)), ns))
        print(
            f"{field:4s} {name:<34s} max err {rows[-1][1]:9.2e}  median {rows[-1][2]:9.2e}  {ns:9.1f} ns/eval",
            flush=True,
        )
    return rows


def pareto_front(rows):
    """Indices of rows not dominated in (time, max error)."""
    front = []
    for i, (_, e, _, t) in enumerate(rows):
        if not any(
            (t2 <= t and e2 <= e) and (t2 < t or e2 < e) for j, (_, e2, _, t2) in enumerate(rows) if j != i
        ):
            front.append(i)
    return sorted(front, key=lambda i: rows[i][3])


def plot(field, rows, path, section=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    front = pareto_front(rows)
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    floor_err = 1e-17
    for i, (name, e, _, t) in enumerate(rows):
        ax.scatter(t, max(e, floor_err), c="C3" if i in front else "C0", s=22)
        ax.annotate(name, (t, max(e, floor_err)), fontsize=5.5, xytext=(3, 2), textcoords="offset points")
    ax.plot(
        [rows[i][3] for i in front],
        [max(rows[i][1], floor_err) for i in front],
        "C3--",
        lw=1,
        label="Pareto front",
    )
    ax.axhline(1e-2, color="grey", lw=0.7, ls=":", label="1e-2")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per evaluation [ns] (2-core CPU, jit, 2^15 pairs)")
    ref = "its own reference" if section is not None else "the converged model"
    ax.set_ylabel(f"max relative error vs {ref} (floor 1e-3)")
    what = f"{'bcsdf_far' if field == 'far' else 'bcsdf (near field)'}"
    where = "" if section is None else f", ellipse aspect {ASPECT} at {math.degrees(ROTATION):.0f} deg"
    ax.set_title(f"hairjax {what}{where}: error vs time")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main():
    os.makedirs(FIG, exist_ok=True)
    lines, record = [], {}
    ellipse = f"elliptical section (aspect {ASPECT} at {math.degrees(ROTATION):.0f} deg)"
    runs = (
        ("far", "far", "far field", far_variants(), None),
        ("near", "near", "near field", near_variants(), None),
        ("far_ellipse", "far", f"far field, {ellipse}", far_ellipse_variants(), ELLIPSE),
        ("near_ellipse", "near", f"near field, {ellipse}", near_ellipse_variants(), ELLIPSE),
    )
    for run, field, heading, variants, section in runs:
        rows = measure(field, variants, section)
        plot(field, rows, os.path.join(FIG, f"pareto_{run}.png"), section)
        front = set(pareto_front(rows))
        record[run] = [
            {"variant": name, "max_error": e, "median_error": m, "ns_per_eval": t, "pareto": i in front}
            for i, (name, e, m, t) in enumerate(rows)
        ]
        lines += [
            f"\n### {heading}\n",
            "| variant | max error | median error | ns/eval | Pareto |",
            "|---|---|---|---|---|",
        ]
        for i, (name, e, m, t) in enumerate(sorted(rows, key=lambda r: r[3])):
            lines.append(
                f"| {name} | {e:.2e} | {m:.2e} | {t:.1f} | {'*' if rows.index((name, e, m, t)) in front else ''} |"
            )
    with open(os.path.join(FIG, "pareto_table.md"), "w") as fh:
        fh.write("<!-- written by experiments/pareto.py -->\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
