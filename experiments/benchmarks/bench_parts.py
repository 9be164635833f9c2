"""Micro-benchmarks behind docs/performance.md: elementary ops, channels, validation.

Run: python experiments/benchmarks/bench_parts.py   (float32, 1e6 elements, min of 5)
Prints ns per element for jnp.arctan2 vs hairjax's polynomial atan2 and other primitives,
then the near-field kernel with 1 vs 3 channels and with / without input validation, and the
number of N-element arrays XLA writes in the forward and gradient programs.
"""

import re
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e

import hairjax
from hairjax import _bcsdf as B
from hairjax._attenuation import PathGeometry
from hairjax._safe import atan2

N = 1_000_000


def timed(fn, *args, reps=5):
    f = jax.jit(fn)
    jax.block_until_ready(f(*args))
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best / N * 1e9


def materialised_arrays(fn, *args):
    """How many arrays of N elements the compiled program holds (inputs and output included)."""
    text = jax.jit(fn).lower(*args).compile().as_text().split("ENTRY")[1]
    return len(re.findall(r"= f32\[%d[,\]]" % N, text))


def unit(rng):
    v = rng.normal(size=(N, 3))
    return jnp.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), jnp.float32)


def kernel_unchecked(p, wo, wi, h, drop=()):
    """The near-field kernel without validation; ``drop`` replaces parts by cheap stand-ins
    ("M": every M_p = cos theta_i, "N": every N_p = Re e^{i phi}, "geometry": F, 1 - F and l
    from h alone) to see what each part costs (an ablation, not a model)."""
    so, co, _ = B.direction_angles(wo)
    si, ci, _ = B.direction_angles(wi)
    azimuth = B.relative_azimuth(wo, wi)
    if "M" in drop:
        m = [ci] * 4
    else:
        m = B.longitudinal_lobes(p, so, co, si, ci, p_max=3, longitudinal="exact")
    if "N" in drop:
        n = [azimuth.re] * 3
    else:
        n = B.azimuthal_lobes(p, so, co, azimuth, h, p_max=3, detector="logistic")
    if "geometry" in drop:
        geometry = PathGeometry(0.04 + 0.1 * h * h, 0.96 - 0.1 * h * h, 2.0 - h * h)
    else:
        geometry = B.path_geometry(h, so, co, p.eta)
    return B.lobe_sum(p, m, n, geometry, True)


def main():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0.1, 50, N), jnp.float32)
    y = jnp.asarray(rng.uniform(-1, 1, N), jnp.float32)
    print("elementwise, ns per element (float32):")
    for name, fn, args in (
        ("exp", jnp.exp, (x,)), ("log", jnp.log, (x,)), ("sqrt", jnp.sqrt, (x,)), ("tanh", jnp.tanh, (x,)),
        ("i0e", i0e, (x,)), ("sin (libm)", jnp.sin, (x,)), ("jnp.arctan2 (libm)", jnp.arctan2, (y, x)),
        ("hairjax atan2 (polynomial)", atan2, (y, x)),
    ):
        print(f"  {name:28s} {timed(fn, *args):7.2f}")
    wo, wi = unit(rng), unit(rng)
    h = jnp.asarray(rng.uniform(-1, 1, N), jnp.float32)
    f32 = jnp.float32
    p3 = hairjax.HairParams(f32(1.55), jnp.asarray([0.2, 0.5, 1.0], f32), f32(0.3), f32(0.3), f32(0.035))
    p1 = hairjax.HairParams(f32(1.55), jnp.asarray([0.5], f32), f32(0.3), f32(0.3), f32(0.035))
    print("near-field kernel, ns per evaluation (float32):")
    print(f"  bcsdf, 3 channels (validated)     {timed(hairjax.bcsdf, p3, wo, wi, h):7.1f}")
    print(f"  kernel, 3 channels (unvalidated)  {timed(kernel_unchecked, p3, wo, wi, h):7.1f}")
    print(f"  kernel, 1 channel (unvalidated)   {timed(kernel_unchecked, p1, wo, wi, h):7.1f}")
    # Ablation in cache (2^16 pairs, 16 calls): what each part of the kernel costs.
    m = 1 << 16
    parts = [(wo[i:i + m], wi[i:i + m], h[i:i + m]) for i in range(0, N - m + 1, m)]
    print(f"ablation, ns per evaluation in calls of {m} pairs (float32, 3 channels, unvalidated):")
    for drop in ((), ("M",), ("N",), ("geometry",), ("M", "N", "geometry")):
        f = jax.jit(lambda p, a, b, c, drop=drop: kernel_unchecked(p, a, b, c, drop))
        jax.block_until_ready(f(p3, *parts[0]))
        best = np.inf
        for _ in range(5):
            t = time.perf_counter()
            jax.block_until_ready([f(p3, *q) for q in parts])
            best = min(best, time.perf_counter() - t)
        name = "full kernel" if not drop else "without " + ", ".join(drop)
        print(f"  {name:32s} {best / (len(parts) * m) * 1e9:7.1f}")
    # XLA on CPU writes every expensive op with several uses (and every per-sample value the
    # channel loop reads) to memory: count the N-element arrays of the optimised programs.
    grad = jax.grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c).sum())
    closed = jax.grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c, gradient="closed").sum())
    print("N-element arrays in XLA's optimised program (bcsdf, float32, docs/performance.md):")
    for name, fn in (("forward", hairjax.bcsdf), ("gradient w.r.t. all parameters", grad),
                     ("  the same, gradient='closed'", closed), ("  bcsdf_value_and_grad", hairjax.bcsdf_value_and_grad)):
        print(f"  {name:32s} {materialised_arrays(fn, p3, wo, wi, h):5d}")


if __name__ == "__main__":
    main()
