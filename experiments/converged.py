"""How far the residual lobe is from the converged model, by hair colour and p_max.

For black, brown, blond and white hair (sigma_a = c x pbrt's eumelanin, c = 8, 1.3, 0.3, 0),
eta = 1.55, beta_m = 0.1, beta_n = 0.2, alpha = 2 deg, on 512 random direction pairs (h
uniform in [-1, 1] for the near field): the max of |f - f_conv| / max(|f_conv|, 1e-3) of
``bcsdf(p_max=P)`` and ``bcsdf_far(p_max=P, azimuthal="reference")`` (the residual lobe
included) against ``hairjax.converged`` (docs/models.md, "The converged model"), for
P = 3, 8, 16. Prints the table of docs/models.md and writes the figures, with the machine, to
experiments/benchmarks/results/converged.json (~1.5 min, most of it the white fiber's far
field). Run::

    python experiments/converged.py
"""

import os
import sys
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import hairjax  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "benchmarks"))
import _results  # noqa: E402

EU = np.array([0.419, 0.697, 1.37])
COLOURS = {"black": 8.0, "brown": 1.3, "blond": 0.3, "white": 0.0}
P_MAX = (3, 8, 16)
FLOOR = 1e-3


def main():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(2, 512, 3))
    wo, wi = w / np.linalg.norm(w, axis=-1, keepdims=True)
    h = rng.uniform(-1.0, 1.0, 512)
    near_conv = jax.jit(hairjax.converged.bcsdf)
    far_conv = jax.jit(hairjax.converged.bcsdf_far)
    near = jax.jit(hairjax.bcsdf, static_argnames="p_max")
    far = jax.jit(
        lambda p, a, b, k: hairjax.bcsdf_far(p, a, b, p_max=k, azimuthal="reference"), static_argnums=3
    )
    record, lines = {}, []
    lines.append(
        "| hair (c) | "
        + " | ".join(f"near, p_max {k}" for k in P_MAX)
        + " | "
        + " | ".join(f"far, p_max {k}" for k in P_MAX)
        + " | seconds (converged near, far) |"
    )
    lines.append("|---" * (2 * len(P_MAX) + 2) + "|")
    for name, c in COLOURS.items():
        params = hairjax.HairParams(1.55, c * EU, 0.1, 0.2, np.radians(2.0))
        t0 = time.perf_counter()
        ref_near = np.asarray(near_conv(params, wo, wi, h))
        t1 = time.perf_counter()
        ref_far = np.asarray(far_conv(params, wo, wi))
        t2 = time.perf_counter()

        def error(v, ref):
            return float(np.max(np.abs(np.asarray(v) - ref) / np.maximum(np.abs(ref), FLOOR)))

        e_near = [error(near(params, wo, wi, h, p_max=k), ref_near) for k in P_MAX]
        e_far = [error(far(params, wo, wi, k), ref_far) for k in P_MAX]
        record[name] = dict(c=c, p_max=P_MAX, near=e_near, far=e_far, seconds=(t1 - t0, t2 - t1))
        cells = " | ".join(f"{e:.1e}" for e in e_near + e_far)
        lines.append(f"| {name}, c = {c:g} | {cells} | {t1 - t0:.1f}, {t2 - t1:.1f} |")
        print(lines[-1], flush=True)
    print("\n".join(lines))
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
