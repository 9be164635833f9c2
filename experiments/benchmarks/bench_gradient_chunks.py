"""Forward, autodiff gradient, closed-form gradient and bcsdf_value_and_grad by chunk size.

Run: python experiments/benchmarks/bench_gradient_chunks.py [--xla-defaults] [CHUNK ...]
(float32, 2^20 pairs in pre-sliced chunks, the four rows interleaved, fastest of 5; default
chunks 2^14, 2^16, 2^18 and one call). Prints ns per evaluation (one pair, 3 channels) and
each gradient's cost over the forward's at the same chunk size (docs/performance.md).
Compiled with hairjax.compiler_options() (512-bit vectors on CPU), as hairjax's chunked
drivers are; ``--xla-defaults`` compiles with XLA's default options instead. The raw figures
and the machine are written to ``results/bench_gradient_chunks.json`` (``_results.py``).
"""

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import hairjax

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _results  # noqa: E402

N = 1 << 20
rng = np.random.default_rng(0)


def unit():
    v = rng.normal(size=(N, 3))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


wo, wi = unit(), unit()
h = rng.uniform(-1, 1, N).astype(np.float32)
f32 = np.float32
p = hairjax.HairParams(f32(1.55), np.asarray([0.2, 0.4, 0.8], f32), f32(0.3), f32(0.3), f32(0.035))
argv = sys.argv[1:]
options = {} if "--xla-defaults" in argv else hairjax.compiler_options()
print(f"compiler_options = {options}")


def jit(f):
    return jax.jit(f, compiler_options=options) if options else jax.jit(f)


fwd = jit(hairjax.bcsdf)
auto = jit(jax.value_and_grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c).sum()))
closed = jit(jax.value_and_grad(lambda p, a, b, c: hairjax.bcsdf(p, a, b, c, gradient="closed").sum()))
fused = jit(hairjax.bcsdf_value_and_grad)
fns = dict(fwd=fwd, auto=auto, closed=closed, fused=fused)
chunks = [int(c) for c in argv if c != "--xla-defaults"] or [1 << 14, 1 << 16, 1 << 18, N]
record = {"pairs": N, "compiler_options": options, "ns_per_pair_by_chunk": {}}

for c in chunks:
    parts = [
        (jnp.asarray(wo[i : i + c]), jnp.asarray(wi[i : i + c]), jnp.asarray(h[i : i + c]))
        for i in range(0, N, c)
    ]
    for f in fns.values():
        jax.block_until_ready(f(p, *parts[0]))  # compile
    best = {k: np.inf for k in fns}
    for _ in range(5):
        for name, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready([f(p, *q) for q in parts])
            best[name] = min(best[name], (time.perf_counter() - t) / N * 1e9)
    print(
        f"chunk {c:8d}: "
        + "  ".join(f"{k} {v:6.1f}" for k, v in best.items())
        + f"  | auto/fwd {best['auto'] / best['fwd']:.2f} closed/fwd {best['closed'] / best['fwd']:.2f} fused/fwd {best['fused'] / best['fwd']:.2f}",
        flush=True,
    )
    record["ns_per_pair_by_chunk"][c] = best

_results.write(__file__, record)
