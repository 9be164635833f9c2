"""The elliptical section against the circle: time per evaluation on the same pairs, one process.

    python experiments/benchmarks/bench_cross_sections.py [--n 262144] [--far-n 16384] [--rounds 7]

Near field: jax.jit(hairjax.bcsdf) with Circle() and with a fixed-rotation Ellipse, and
the ratio (target: at most 3x the circle). Far field: jax.jit(hairjax.bcsdf_far) with the
circle, a fixed rotation and the random orientation (16 orientations). Rounds alternate
between the variants, and each round takes the fastest of 3 calls; the medians over rounds
are printed. float32, RGB, default options (p_max = 3, 64 far-field nodes).
"""

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

import hairjax


def pairs(n, seed=0):
    rng = np.random.default_rng(seed)

    def direction(size):
        theta, phi = rng.uniform(-1.4, 1.4, size), rng.uniform(-np.pi, np.pi, size)
        return np.stack([np.sin(theta), np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi)], -1)

    return (
        jnp.asarray(direction(n), jnp.float32),
        jnp.asarray(direction(n), jnp.float32),
        jnp.asarray(rng.uniform(-1.0, 1.0, n), jnp.float32),
    )


def fastest(f, calls=3):
    best = float("inf")
    for _ in range(calls):
        t = time.perf_counter()
        jax.block_until_ready(f())
        best = min(best, time.perf_counter() - t)
    return best


def compare(variants, rounds):
    """Median over alternating rounds of each variant's fastest-of-3 time, in seconds."""
    for f in variants.values():
        jax.block_until_ready(f())  # compile
    times = {k: [] for k in variants}
    for _ in range(rounds):
        for k, f in variants.items():
            times[k].append(fastest(f))
    return {k: statistics.median(v) for k, v in times.items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1 << 18)
    ap.add_argument("--far-n", type=int, default=1 << 14)
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    params = hairjax.HairParams(eta=1.55, sigma_a=[0.55, 0.91, 1.78], beta_m=0.3, beta_n=0.3, alpha=0.035)
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    ellipse = hairjax.Ellipse(jnp.float32(1.2), jnp.float32(0.85), jnp.float32(0.4))
    random = hairjax.Ellipse(jnp.float32(1.2), jnp.float32(0.85), None)
    circle = hairjax.Circle()
    near = jax.jit(hairjax.bcsdf)
    far = jax.jit(hairjax.bcsdf_far)

    wo, wi, h = pairs(args.n)
    t = compare(
        {
            "circle": lambda: near(params, wo, wi, h, cross_section=circle),
            "ellipse": lambda: near(params, wo, wi, h, cross_section=ellipse),
        },
        args.rounds,
    )
    print(f"near field, {args.n} pairs (ns per evaluation, median of {args.rounds} alternating rounds):")
    for k, v in t.items():
        print(f"  {k:8s} {1e9 * v / args.n:8.1f}")
    print(f"  ellipse / circle: {t['ellipse'] / t['circle']:.2f} (target <= 3)")

    wo, wi, _ = pairs(args.far_n, seed=1)
    t = compare(
        {
            "circle": lambda: far(params, wo, wi, cross_section=circle),
            "ellipse": lambda: far(params, wo, wi, cross_section=ellipse),
            "random": lambda: far(params, wo, wi, cross_section=random),
        },
        args.rounds,
    )
    print(f"far field, {args.far_n} pairs, 64 nodes (ns per evaluation):")
    for k, v in t.items():
        print(f"  {k:8s} {1e9 * v / args.far_n:10.1f}   ({v / t['circle']:.2f} x circle)")


if __name__ == "__main__":
    main()
