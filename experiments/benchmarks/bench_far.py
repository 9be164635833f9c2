"""The far field's cost and error by azimuthal roughness: the default rule against fixed rules.

For each beta_n, every rule's time per evaluation (``jax.jit(bcsdf_far)``, float32, on
--pairs random pairs, fastest of --reps calls) and its max relative error (floor 1e-3)
against ``azimuthal="reference"`` (float64) on 512 probe pairs: the default ``order=None``
(rule chosen from beta_n, hairjax._farfield.FAR_LEVELS), Gauss-Legendre of 64 and 256 nodes,
and the panel rule on 128 and 256 panels. Circle and the equal-area ellipse of aspect 0.7 at
30 deg. Writes results/bench_far.json. Run::

    python experiments/benchmarks/bench_far.py            # ~4 min on 2 cores
"""

import argparse
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

import _results  # noqa: E402

import hairjax  # noqa: E402

FLOOR = 1e-3
ELLIPSE = hairjax.Ellipse(0.7**-0.5, 0.7**0.5, math.radians(30.0))
RULES = {
    "default (order=None)": {},
    "gauss 64": dict(order=64),
    "gauss 256": dict(order=256),
    "panels 128": dict(azimuthal="panels", order=128),
    "panels 256": dict(azimuthal="panels", order=256),
}


def pairs(n, seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return w[0], w[1]


def params(beta_n, dtype):
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return hairjax.HairParams(c(1.55), c([0.25, 0.4, 0.7]), c(0.3), c(beta_n), c(math.radians(2.0)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=1 << 13)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--beta-n", type=float, nargs="+", default=[0.6, 0.3, 0.2, 0.1, 0.03, 0.01])
    args = ap.parse_args()
    wo, wi = pairs(512, 0)
    two, twi = (jnp.asarray(x, jnp.float32) for x in pairs(args.pairs, 1))
    rows = []
    for section_name, section in (("circle", hairjax.Circle()), ("ellipse", ELLIPSE)):
        for bn in args.beta_n:
            ref = np.asarray(
                jax.jit(
                    lambda p, a, b: hairjax.bcsdf_far(p, a, b, azimuthal="reference", cross_section=section)
                )(params(bn, jnp.float64), jnp.asarray(wo), jnp.asarray(wi))
            )
            for name, kw in RULES.items():
                f = jax.jit(lambda p, a, b, kw=kw: hairjax.bcsdf_far(p, a, b, cross_section=section, **kw))
                v = np.asarray(f(params(bn, jnp.float64), jnp.asarray(wo), jnp.asarray(wi)))
                err = float(np.max(np.abs(v - ref) / np.maximum(np.abs(ref), FLOOR)))
                p32 = params(bn, jnp.float32)
                f(p32, two, twi).block_until_ready()
                ts = []
                for _ in range(args.reps):
                    t0 = time.perf_counter()
                    f(p32, two, twi).block_until_ready()
                    ts.append(time.perf_counter() - t0)
                ns = min(ts) / args.pairs * 1e9
                rows.append(dict(section=section_name, beta_n=bn, rule=name, max_error=err, ns_per_eval=ns))
                print(
                    f"{section_name:8s} beta_n={bn:5.2f} {name:22s} max err {err:9.2e} {ns:9.0f} ns/eval",
                    flush=True,
                )
    _results.write("bench_far", dict(pairs=args.pairs, reps=args.reps, rows=rows))


if __name__ == "__main__":
    main()
