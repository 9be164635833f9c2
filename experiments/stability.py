"""The stability map: where each hairjax method fails.

A method *fails* at a point when any value or any gradient (w.r.t. the five parameters
eta, sigma_a, beta_m, beta_n, alpha, and w.r.t. h for the near field) is non-finite, or its
error against the high-accuracy reference exceeds 1e-2:

    err = max over channels and probe directions of |f - f_ref| / max(|f_ref|, 1e-3),

f_ref = the same lobes in float64 with the exact Bessel function (near field: ``bcsdf``
defaults in float64; far field: ``bcsdf_far(azimuthal="reference")`` in float64; for the
elliptical methods both with the same ``Ellipse``). The floor
1e-3 is about 1 % of the uniform bracket 1/(4 pi), so near-zero values (dark hair, off-lobe)
do not count as relative failures. Marschner's root sum is the beta_n -> 0 limit, so it is
scored against the reference at the same beta_n (it fails wherever roughness matters).

Each cell of a slice is scored on K = 12 fixed probe directions wi (``probe_wi``: the
specular cone, the backward TRT region, grazing and axial directions). Slices (other
parameters at BASE):
  A  theta_o in [-90, 90] deg x h in [-1, 1]         (near field; far field: theta_o x theta_i)
  B  beta_m x beta_n in [0.01, 1] (log)               (Bessel overflow, quadrature aliasing)
  C  sigma_a in {0} U [1e-3, 1e3] (log) x eta in [1.01, 2.5]
  D  eta in [1.01, 2.5] x theta_o                      (TRT caustic, its merge at eta' = 2)
in float32 and float64. Writes ``docs/figures/stability_<slice>.png`` and
``docs/figures/stability_table.md`` (fraction of failing cells per method, slice and
dtype, and the first failure reason). Run::

    python experiments/stability.py            # full grids (a few minutes on 2 cores)
    python experiments/stability.py --quick    # coarse grids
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

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
FIG = os.path.join(ROOT, "docs", "figures")
TOL, FLOOR = 1e-2, 1e-3
BASE = dict(eta=1.55, sigma_a=(0.25, 0.4, 0.7), beta_m=0.3, beta_n=0.3, alpha=math.radians(2.0))

ASPECT, ROTATION = 0.7, math.radians(30.0)
ELLIPSE = hairjax.Ellipse(ASPECT**-0.5, ASPECT**0.5, ROTATION)

# name -> (kind, kwargs); kind "near" calls bcsdf(params, wo, wi, h), "far" bcsdf_far(params, wo, wi)
METHODS = {
    "near exact (default)": ("near", {}),
    "near pbrt I0": ("near", {"longitudinal": "pbrt"}),
    "near mitsuba I0": ("near", {"longitudinal": "mitsuba"}),
    "near gaussian M_p": ("near", {"longitudinal": "gaussian"}),
    "near gaussian detector": ("near", {"detector": "gaussian"}),
    "near p_max=1 +residual": ("near", {"p_max": 1}),
    "far quadrature 8": ("far", {"order": 8}),
    "far quadrature 16": ("far", {"order": 16}),
    "far quadrature 64": ("far", {"order": 64}),
    "far default (rule from beta_n)": ("far", {}),
    "far marschner": ("far", {"azimuthal": "marschner"}),
    "far marschner_cubic": ("far", {"azimuthal": "marschner_cubic"}),
    # The equal-area ellipse of aspect 0.7 at 30 deg (a typical Asian-to-Caucasian hair's
    # range is 0.6-0.9; docs/cross_sections.md), scored against its own float64 reference.
    "near exact, ellipse": ("near", {"cross_section": ELLIPSE}),
    "far quadrature 64, ellipse": ("far", {"order": 64, "cross_section": ELLIPSE}),
    "far default, ellipse": ("far", {"cross_section": ELLIPSE}),
}


def unit(theta, phi):
    """pbrt frame: x along the fiber, sin theta = w.x, phi = atan2(w.z, w.y)."""
    return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)


def probe_wi(theta_o):
    """K = 12 probe directions for an incident inclination theta_o (radians)."""
    th = np.array(
        [
            -theta_o,
            -theta_o,
            -theta_o,
            -theta_o + 0.3,
            -theta_o - 0.3,
            0.0,
            0.0,
            1.45,
            -1.45,
            math.pi / 2 - 1e-4,
            -theta_o,
            0.7,
        ]
    )
    ph = np.array([0.0, math.pi, 2.4, 1.0, -1.0, math.pi / 2, -2.8, 0.3, math.pi, 0.0, -0.4, 3.1])
    th = np.clip(th, -math.pi / 2, math.pi / 2)
    return unit(th, ph)


def params_of(d, dtype):
    return hairjax.HairParams(
        *(jnp.asarray(d[k], dtype) for k in ("eta", "sigma_a", "beta_m", "beta_n", "alpha"))
    )


def make_eval(kind, kw):
    if kind == "near":

        def f(prm, wo, wi, h):
            return hairjax.bcsdf(prm, wo, wi, h, **kw)
    else:

        def f(prm, wo, wi, h):
            return hairjax.bcsdf_far(prm, wo, wi, **kw)

    return f


def reference_eval(kind, kw):
    """The reference of a method: its own cross-section, exact, in float64 (by the caller)."""
    section = {"cross_section": kw["cross_section"]} if "cross_section" in kw else {}
    if kind == "near":
        return make_eval("near", section)
    return make_eval("far", {"azimuthal": "reference", **section})


def score(kind, kw, cells, dtype):
    """cells: list of (param dict, theta_o, h). Returns (nonfinite_value, nonfinite_grad, err) arrays."""
    f = make_eval(kind, kw)
    ref = reference_eval(kind, kw)
    g_cells = len(cells)

    def stack(key):
        return np.stack([np.broadcast_to(np.asarray(c[0][key], float), np.shape(BASE[key])) for c in cells])  # noqa: E731

    pd = {k: stack(k) for k in BASE}
    theta_o = np.array([c[1] for c in cells])
    h = np.array([c[2] for c in cells])
    wo = unit(theta_o, np.zeros_like(theta_o))  # (G, 3)
    wi = np.stack([probe_wi(t) for t in theta_o])  # (G, K, 3)

    def one(fn, prm, wo_c, wi_c, h_c):
        return fn(prm, jnp.broadcast_to(wo_c, wi_c.shape), wi_c, h_c)

    def loss(prm, wo_c, wi_c, h_c):
        return one(f, prm, wo_c, wi_c, h_c).sum()

    vals = jax.jit(jax.vmap(lambda p, a, b, c: one(f, p, a, b, c)))
    grads = jax.jit(jax.vmap(jax.grad(loss, argnums=(0, 3))))
    refs = jax.jit(jax.vmap(lambda p, a, b, c: one(ref, p, a, b, c)))
    args = (params_of(pd, dtype), jnp.asarray(wo, dtype), jnp.asarray(wi, dtype), jnp.asarray(h, dtype))
    v = np.asarray(vals(*args), np.float64)
    gp, gh = grads(*args)
    g_ok = np.all(np.isfinite(np.asarray(gh, np.float64)).reshape(g_cells, -1), axis=1)
    for leaf in jax.tree_util.tree_leaves(gp):
        g_ok &= np.all(np.isfinite(np.asarray(leaf, np.float64)).reshape(g_cells, -1), axis=1)
    args64 = (params_of(pd, jnp.float64), jnp.asarray(wo), jnp.asarray(wi), jnp.asarray(h))
    r = np.asarray(refs(*args64))
    v_ok = np.all(np.isfinite(v).reshape(g_cells, -1), axis=1)
    with np.errstate(invalid="ignore"):
        err = np.max((np.abs(v - r) / np.maximum(np.abs(r), FLOOR)).reshape(g_cells, -1), axis=1)
    err = np.where(v_ok, err, np.inf)
    return ~v_ok, ~g_ok, err


def slices(n):
    lin = lambda a, b: np.linspace(a, b, n)  # noqa: E731
    logs = lambda a, b: np.geomspace(a, b, n)  # noqa: E731
    out = {}
    th = lin(-math.pi / 2, math.pi / 2)
    out["A"] = (
        "theta_o [deg]",
        np.degrees(th),
        "h",
        lin(-1, 1),
        [(BASE, t, hh) for hh in lin(-1, 1) for t in th],
    )
    bm, bn = logs(0.01, 1.0), logs(0.01, 1.0)
    out["B"] = (
        "beta_m",
        bm,
        "beta_n",
        bn,
        [(dict(BASE, beta_m=a, beta_n=b), 0.3, 0.3) for b in bn for a in bm],
    )
    sa = np.concatenate([[0.0], logs(1e-3, 1e3)[: n - 1]])
    et = lin(1.01, 2.5)
    out["C"] = (
        "sigma_a (all channels)",
        sa,
        "eta",
        et,
        [(dict(BASE, sigma_a=(s, s, s), eta=e), 0.3, 0.3) for e in et for s in sa],
    )
    out["D"] = (
        "theta_o [deg]",
        np.degrees(th),
        "eta",
        et,
        [(dict(BASE, eta=e), t, 0.3) for e in et for t in th],
    )
    return out


def run(n, methods, dtypes):
    results = {}
    for sname, (xl, xs, yl, ys, cells) in slices(n).items():
        for mname in methods:
            kind, kw = METHODS[mname]
            for dt in dtypes:
                if kind == "far" and sname == "A":
                    # no h in the far field: theta_o x theta_i instead (probe set rotated by theta_i)
                    cells_f = [(BASE, t, 0.0) for t in xs / 180 * math.pi]
                    res = tuple(np.tile(r[None], (len(ys), 1)).ravel() for r in score(kind, kw, cells_f, dt))
                else:
                    res = score(kind, kw, cells, dt)
                results[(sname, mname, dt)] = tuple(r.reshape(len(ys), len(xs)) for r in res)
    return results


def failure_map(res):
    bad_v, bad_g, err = res
    return bad_v | bad_g | (err > TOL)


def reason(res):
    bad_v, bad_g, err = res
    parts = []
    if bad_v.any():
        parts.append(f"non-finite value {bad_v.mean():.0%}")
    if bad_g.any():
        parts.append(f"non-finite grad {bad_g.mean():.0%}")
    finite_err = err[np.isfinite(err)]
    if (finite_err > TOL).any():
        parts.append(f"err>1e-2 {np.mean(err > TOL):.0%} (max {finite_err.max():.1e})")
    return "; ".join(parts) or "-"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--n", type=int, default=None)
    a = ap.parse_args()
    n = a.n or (9 if a.quick else 21)
    t0 = time.time()
    methods = list(METHODS)
    dtypes = ("float32", "float64")
    results = run(n, methods, dtypes)
    print(f"evaluated in {time.time() - t0:.0f} s")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(FIG, exist_ok=True)
    sl = slices(n)
    for sname, (xl, xs, yl, ys, _) in sl.items():
        fig, axes = plt.subplots(
            len(dtypes),
            len(methods),
            figsize=(2.0 * len(methods), 2.2 * len(dtypes) + 0.6),
            squeeze=False,
            sharex=True,
            sharey=True,
        )
        for j, mname in enumerate(methods):
            for i, dt in enumerate(dtypes):
                bad_v, bad_g, err = results[(sname, mname, dt)]
                code = np.where(bad_v, 3, np.where(bad_g, 2, np.where(err > TOL, 1, 0)))
                ax = axes[i, j]
                ax.pcolormesh(
                    np.arange(len(xs) + 1),
                    np.arange(len(ys) + 1),
                    code,
                    vmin=0,
                    vmax=3,
                    cmap=matplotlib.colors.ListedColormap(["#e8f5e9", "#ffb74d", "#7b1fa2", "#c62828"]),
                )
                ax.set_title(f"{mname}\n{dt}", fontsize=6)
                ax.set_xticks(
                    [0, len(xs) // 2, len(xs)],
                    [f"{xs[0]:.3g}", f"{xs[len(xs) // 2]:.3g}", f"{xs[-1]:.3g}"],
                    fontsize=5,
                )
                ax.set_yticks(
                    [0, len(ys) // 2, len(ys)],
                    [f"{ys[0]:.3g}", f"{ys[len(ys) // 2]:.3g}", f"{ys[-1]:.3g}"],
                    fontsize=5,
                )
        far_note = " (far field: x = theta_o, rows repeat)" if sname == "A" else ""
        fig.suptitle(
            f"slice {sname}: x = {xl}, y = {yl}{far_note}. green ok, orange err > 1e-2, "
            "purple non-finite gradient, red non-finite value",
            fontsize=7,
        )
        fig.tight_layout()
        fig.savefig(os.path.join(FIG, f"stability_{sname}.png"), dpi=110)
        plt.close(fig)
    lines = [
        "| method | dtype | " + " | ".join(f"slice {s}" for s in sl) + " |",
        "|---|---|" + "---|" * len(sl),
    ]
    for mname in methods:
        for dt in dtypes:
            cells = []
            for s in sl:
                res = results[(s, mname, dt)]
                cells.append(f"{failure_map(res).mean():.0%} fail: {reason(res)}")
            lines.append(f"| {mname} | {dt} | " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    with open(os.path.join(FIG, "stability_table.md"), "w") as fh:
        fh.write(f"<!-- written by experiments/stability.py, n = {n} -->\n" + table + "\n")
    print(table)


if __name__ == "__main__":
    main()
