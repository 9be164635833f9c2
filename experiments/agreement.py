"""Agreement of hairjax with pbrt-v3 and Mitsuba 3, as a markdown table for docs/models.md.

Run: python experiments/agreement.py
- pbrt-v3: its own value table (tests/data/pbrt-v3-hair-values.csv, described in
  tests/data/README.md; 140 evaluations, eta = 1.55, alpha = 0), through hairjax.compat.
- Mitsuba 3: the installed plugin (pip install mitsuba; llvm_ad_rgb needs libllvm19), on
  random direction pairs, through hairjax.compat.mitsuba_eval; skipped if absent.
"""

import csv
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hairjax  # noqa: E402
from hairjax import compat  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))


def find_pbrt_table():
    path = os.path.join(HERE, "..", "tests", "data", "pbrt-v3-hair-values.csv")
    return path if os.path.exists(path) else None


def rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-30)


def pbrt_rows():
    path = find_pbrt_table()
    if path is None:
        return [("pbrt-v3 table", "not found", "", "", "")]
    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(path))]
    col = lambda k: jnp.asarray([r[k] for r in rows])  # noqa: E731
    params = hairjax.HairParams(
        jnp.full(len(rows), 1.55), col("sigma_a")[:, None], col("beta_m"), col("beta_n"), jnp.zeros(len(rows))
    )
    wo = jnp.stack([col("wo_x"), col("wo_y"), col("wo_z")], -1)
    wi = jnp.stack([col("wi_x"), col("wi_y"), col("wi_z")], -1)
    h = col("h")
    out = []
    for bessel in ("pbrt", "exact"):
        f = jax.vmap(lambda p, a, b, c: compat.pbrt_f(p, a, b, c, bessel=bessel))(params, wo, wi, h)[:, 0]
        pdf = jax.vmap(lambda p, a, b, c: compat.pbrt_pdf(p, a, b, c, bessel=bessel))(params, wo, wi, h)
        e_f, e_p = rel(f, col("f")), rel(pdf, col("pdf"))
        out.append(
            (
                f"pbrt-v3 value table, f (bessel={bessel})",
                f"{np.max(e_f):.1e}",
                f"{np.quantile(e_f, 0.999):.1e}",
                f"{np.median(e_f):.1e}",
                f"{len(rows)}",
            )
        )
        out.append(
            (
                f"pbrt-v3 value table, pdf (bessel={bessel})",
                f"{np.max(e_p):.1e}",
                f"{np.quantile(e_p, 0.999):.1e}",
                f"{np.median(e_p):.1e}",
                f"{len(rows)}",
            )
        )
    return out


def mitsuba_rows():
    try:
        from peers import mitsuba_hair_eval, mitsuba_variants
    except Exception as e:  # noqa: BLE001 - report and continue
        return [("Mitsuba 3", f"unavailable ({e})", "", "", "")]
    variants = mitsuba_variants()
    if "llvm_ad_rgb" not in variants:
        return [("Mitsuba 3", "unavailable (llvm_ad_rgb)", "", "", "")]
    rng = np.random.default_rng(7)
    n = 20000

    def dirs():
        v = rng.normal(size=(n, 3))
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    wi, wo = dirs(), dirs()
    out = []
    for beta_m, beta_n, alpha_deg in ((0.3, 0.3, 2.0), (0.1, 0.15, -3.0), (0.7, 0.9, 0.0)):
        sigma_a = (0.2, 0.6, 1.4)
        ref = mitsuba_hair_eval(
            wi, wo, eta=1.55, sigma_a=sigma_a, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg
        )
        params = hairjax.HairParams.from_degrees(
            eta=1.55, sigma_a=sigma_a, beta_m=beta_m, beta_n=beta_n, alpha_deg=alpha_deg
        )
        for bessel in ("mitsuba", "exact"):
            val = np.asarray(compat.mitsuba_eval(params, jnp.asarray(wi), jnp.asarray(wo), bessel=bessel))
            big = ref > 1e-4 * ref.max()
            e = rel(val, ref)[big]
            out.append(
                (
                    f"Mitsuba 3 eval, beta=({beta_m}, {beta_n}), alpha={alpha_deg} deg (bessel={bessel})",
                    f"{np.max(e):.1e}",
                    f"{np.quantile(e, 0.999):.1e}",
                    f"{np.median(e):.1e}",
                    f"{int(big.sum())}",
                )
            )
    return out


if __name__ == "__main__":
    print("| comparison | max rel. error | 99.9th percentile | median | values |")
    print("|---|---|---|---|---|")
    for row in pbrt_rows() + mitsuba_rows():
        print("| " + " | ".join(row) + " |")
