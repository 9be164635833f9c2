"""Micro-benchmarks behind docs/performance.md: elementary ops, channels, validation.

Run: python experiments/benchmarks/bench_parts.py   (float32, 1e6 elements, min of 5)
Prints ns per element for jnp.arctan2 vs hairjax's polynomial atan2 and other primitives,
then the near-field kernel with 1 vs 3 channels and with / without input validation, the
number of N-element arrays XLA writes in the forward and gradient programs, and the memory
traffic between the forward's fusions with what one array access costs here. The raw
figures and the machine are written to ``results/bench_parts.json`` (``_results.py``).
"""

import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import i0e

import hairjax
from hairjax import _bcsdf as B
from hairjax._attenuation import (
    PathGeometry,
    absorb,
    attenuation_from_factors,
    path_geometry,
    residual_from_factors,
)
from hairjax._azimuthal import near_field_terms
from hairjax._chunked import FORWARD_CHUNK
from hairjax._directions import direction_angles, relative_azimuth
from hairjax._longitudinal import longitudinal_terms
from hairjax._safe import atan2

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _results  # noqa: E402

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


def _elements(shape_text, n):
    """Elements per sample of the arrays in an HLO shape (a tuple or one array) with leading axis n."""
    total = 0
    for dims in re.findall(r"\w+\[([\d,]*)\]", shape_text):
        d = [int(x) for x in dims.split(",") if x]
        if d and d[0] == n:
            total += int(np.prod(d[1:], dtype=np.int64))
    return total


def fusion_traffic(compiled, n):
    """(fusions, writes, reads) of the entry computation, in float elements per sample.

    Each fusion of XLA's CPU backend is one loop that reads its operands from memory and
    writes its result; an (n, 3) operand counts 3 (its cache lines are read whole).
    """
    entry = compiled.as_text().split("ENTRY", 1)[1]
    size, fusions, writes, reads = {}, 0, 0, 0
    pattern = r"\s*(?:ROOT )?%([\w.\-]+) = (\(.*?\)|\w+\[[\d,]*\](?:\{[\d,]*\})?) ([\w\-]+)\((.*?)\)"
    for line in entry.splitlines():
        m = re.match(pattern, line)
        if not m:
            continue
        name, shape, op, operands = m.groups()
        size[name] = _elements(shape, n)
        if op != "fusion":
            continue
        w, r = size[name], sum(size.get(o, 0) for o in re.findall(r"%([\w.\-]+)", operands))
        if w or r:
            fusions, writes, reads = fusions + 1, writes + w, reads + r
    return fusions, writes, reads


def best_per_call(f, args, reps):
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t)
    return best


def memory_traffic(p, wo, wi, h):
    """The forward's traffic between fusions against what one array access costs (docs/performance.md)."""
    n = FORWARD_CHUNK
    options = hairjax.compiler_options()
    a = [q[:n] for q in (wo, wi, h)]
    fwd = jax.jit(hairjax.bcsdf, compiler_options=options).lower(p, *a).compile()
    fusions, writes, reads = fusion_traffic(fwd, n)
    # One array access: streaming loops at the same size, y = 2x + 1 (2 accesses per element)
    # and y = ab + cd (5), each minus the cost of a call on 256 elements (dispatch, fork-join).
    x = [jnp.asarray(np.random.default_rng(k).uniform(0.5, 2.0, n), jnp.float32) for k in range(4)]
    one = jax.jit(lambda u: u * 2.0 + 1.0, compiler_options=options)
    four = jax.jit(lambda u, v, s, t: u * v + s * t, compiler_options=options)
    cost = []
    for f, args, accesses in ((one, x[:1], 2), (four, x, 5)):
        jax.block_until_ready(f(*args))
        small = best_per_call(f, [u[:256] for u in args], 20)
        cost.append((best_per_call(f, args, 20) - small) / (n * accesses) * 1e9)
    jax.block_until_ready(fwd(p, *a))
    call = best_per_call(fwd, [p, *a], 7)
    a256 = [p, *(q[:256] for q in a)]
    tiny = jax.jit(hairjax.bcsdf, compiler_options=options).lower(*a256).compile()
    jax.block_until_ready(tiny(*a256))
    fixed = best_per_call(tiny, a256, 20)
    lo, hi = min(cost), max(cost)
    print(f"memory traffic of the forward in calls of {n} pairs (float32, {options}):")
    print(f"  fusions over per-pair arrays     {fusions:5d}")
    print(f"  array accesses per pair          {writes + reads:5d}  ({writes} written, {reads} read)")
    print(f"  one array access (streaming)     {lo:7.3f}-{hi:.3f} ns per element")
    print(
        f"  => traffic alone                 {(writes + reads) * lo:7.1f}-{(writes + reads) * hi:.1f} ns per pair"
    )
    print(
        f"  forward, measured                {call / n * 1e9:7.1f} ns per pair ({call * 1e3:.2f} ms per call)"
    )
    print(
        f"  of which a call's fixed cost     {fixed / n * 1e9:7.1f} ns per pair ({fixed * 1e6:.0f} us per call, 256 pairs)"
    )
    return {
        "pairs_per_call": n,
        "compiler_options": options,
        "fusions": fusions,
        "writes_per_pair": writes,
        "reads_per_pair": reads,
        "ns_per_access": [lo, hi],
        "forward_ns_per_pair": call / n * 1e9,
        "fixed_cost_us_per_call_256_pairs": fixed * 1e6,
    }


def unit(rng):
    v = rng.normal(size=(N, 3))
    return jnp.asarray(v / np.linalg.norm(v, axis=1, keepdims=True), jnp.float32)


def kernel_unchecked(p, wo, wi, h, drop=()):
    """The near-field kernel without validation; ``drop`` replaces parts by cheap stand-ins
    ("M": every M_p = cos theta_i, "N": every N_p = Re e^{i phi}, "geometry": F, 1 - F and l
    from h alone) to see what each part costs (an ablation, not a model)."""
    so, co, _ = direction_angles(wo)
    si, ci, _ = direction_angles(wi)
    azimuth = relative_azimuth(wo, wi)
    if "M" in drop:
        m = [ci] * 4
    else:
        m = longitudinal_terms(p.beta_m, p.alpha, so, co, si, ci, p_max=3, longitudinal="exact")
    if "N" in drop:
        w = [m_p * azimuth.re for m_p in m[:3]]
    else:
        w = near_field_terms(p.eta, p.beta_n, so, co, azimuth, h, p_max=3, detector="logistic", weights=m[:3])
    if "geometry" in drop:
        geometry = PathGeometry(0.04 + 0.1 * h * h, 0.96 - 0.1 * h * h, 2.0 - h * h)
    else:
        geometry = path_geometry(h, so, co, p.eta)
    pf = absorb(geometry, p.sigma_a, channel_axis=True)
    terms = [attenuation_from_factors(k, pf) for k in range(3)] + [residual_from_factors(3, pf)]
    return B.lobe_sum(w + [m[3] / (2.0 * np.pi)], terms, True)


def main():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(0.1, 50, N), jnp.float32)
    y = jnp.asarray(rng.uniform(-1, 1, N), jnp.float32)
    record = {"elementwise_ns": {}, "kernel_ns": {}, "ablation_ns": {}, "arrays": {}}
    print("elementwise, ns per element (float32):")
    for name, fn, args in (
        ("exp", jnp.exp, (x,)),
        ("log", jnp.log, (x,)),
        ("sqrt", jnp.sqrt, (x,)),
        ("tanh", jnp.tanh, (x,)),
        ("i0e", i0e, (x,)),
        ("sin (libm)", jnp.sin, (x,)),
        ("jnp.arctan2 (libm)", jnp.arctan2, (y, x)),
        ("hairjax atan2 (polynomial)", atan2, (y, x)),
    ):
        record["elementwise_ns"][name] = timed(fn, *args)
        print(f"  {name:28s} {record['elementwise_ns'][name]:7.2f}")
    wo, wi = unit(rng), unit(rng)
    h = jnp.asarray(rng.uniform(-1, 1, N), jnp.float32)
    f32 = jnp.float32
    p3 = hairjax.HairParams(f32(1.55), jnp.asarray([0.2, 0.5, 1.0], f32), f32(0.3), f32(0.3), f32(0.035))
    p1 = hairjax.HairParams(f32(1.55), jnp.asarray([0.5], f32), f32(0.3), f32(0.3), f32(0.035))
    print("near-field kernel, ns per evaluation (float32):")
    for name, fn, p in (
        ("bcsdf, 3 channels (validated)", hairjax.bcsdf, p3),
        ("kernel, 3 channels (unvalidated)", kernel_unchecked, p3),
        ("kernel, 1 channel (unvalidated)", kernel_unchecked, p1),
    ):
        record["kernel_ns"][name] = timed(fn, p, wo, wi, h)
        print(f"  {name:33s} {record['kernel_ns'][name]:7.1f}")
    # Ablation in cache (2^16 pairs, 16 calls): what each part of the kernel costs.
    m = 1 << 16
    parts = [(wo[i : i + m], wi[i : i + m], h[i : i + m]) for i in range(0, N - m + 1, m)]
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
        record["ablation_ns"][name] = best / (len(parts) * m) * 1e9
        print(f"  {name:32s} {record['ablation_ns'][name]:7.1f}")
    # XLA on CPU writes every expensive op with several uses (and every per-sample value the
    # channel loop reads) to memory: count the N-element arrays of the optimised programs.
    grad = jax.grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c).sum())
    closed = jax.grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c, gradient="closed").sum())
    print("N-element arrays in XLA's optimised program (bcsdf, float32, docs/performance.md):")
    for name, fn in (
        ("forward", hairjax.bcsdf),
        ("gradient w.r.t. all parameters", grad),
        ("  the same, gradient='closed'", closed),
        ("  bcsdf_value_and_grad", hairjax.bcsdf_value_and_grad),
    ):
        record["arrays"][name.strip()] = materialised_arrays(fn, p3, wo, wi, h)
        print(f"  {name:32s} {record['arrays'][name.strip()]:5d}")
    record["memory_traffic"] = memory_traffic(p3, wo, wi, h)
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
