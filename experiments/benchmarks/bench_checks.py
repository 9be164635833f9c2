"""What the input checks and the host's allocator cost the compiled forward (docs/performance.md).

Three measurements, each printed (nothing asserted; run by hand):

1. Back-to-back calls of one compiled bcsdf program: with its check in the program (an
   ``equinox.error_if`` host callback, as under your own ``jax.jit``) against the same check
   returned as an output (``hairjax._validate.deferred``, what the chunked drivers compile).
2. JAX's persistent compilation cache: the first chunked forward and chunked_value_and_grad
   call in a fresh process, with an empty cache and again with the cache the first process
   wrote (two subprocesses).
3. Minor page faults per chunked forward call on 2^20 pairs, next to its time: fresh output
   buffers that the C library hands back to the OS are faulted in again on the next call.
   Run once as is and once with
   ``GLIBC_TUNABLES=glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=2147483648``
   to see the time without them.

    python experiments/benchmarks/bench_checks.py [--rounds 3] [--skip-cache]

The raw figures and the machine are written to ``results/bench_checks.json`` (``_results.py``).
"""

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import hairjax
from hairjax import _validate

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _results  # noqa: E402

PARAMS = hairjax.HairParams(1.55, jnp.asarray([0.2, 0.4, 0.8], jnp.float32), 0.3, 0.3, float(np.deg2rad(2.0)))


def pairs(n, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(2, n, 3))
    w /= np.linalg.norm(w, axis=-1, keepdims=True)
    return (
        jnp.asarray(w[0], jnp.float32),
        jnp.asarray(w[1], jnp.float32),
        jnp.asarray(rng.uniform(-1, 1, n), jnp.float32),
    )


def back_to_back(n, rounds, calls=100):
    """us per call of `calls` calls dispatched in a row, fastest over `rounds`, interleaved."""
    wo, wi, h = pairs(n)
    opts = hairjax.compiler_options()
    # Fresh lambdas: jax caches traces per function, and the two programs must be traced apart.
    programs = {
        "check in the program (error_if)": jax.jit(lambda *a: hairjax.bcsdf(*a), compiler_options=opts),
        "check returned (deferred)": jax.jit(
            _validate.deferred(lambda *a: hairjax.bcsdf(*a)), compiler_options=opts
        ),
    }
    compiled = {k: f.lower(PARAMS, wo, wi, h).compile() for k, f in programs.items()}
    best = {k: np.inf for k in compiled}
    for _ in range(rounds):
        for k, c in compiled.items():
            jax.block_until_ready(c(PARAMS, wo, wi, h))
            t0 = time.perf_counter()
            for _ in range(calls):
                out = c(PARAMS, wo, wi, h)
            jax.block_until_ready(out)
            best[k] = min(best[k], (time.perf_counter() - t0) / calls * 1e6)
    for k, us in best.items():
        print(f"  {n:>7} pairs, {k:<32} {us:9.1f} us per call ({us * 1e3 / n:6.2f} ns per pair)")
    return {"pairs": n, "calls": calls, "rounds": rounds, "us_per_call": best}


_FIRST_CALL = """
import sys, time
import jax, numpy as np, jax.numpy as jnp
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
import hairjax
rng = np.random.default_rng(0)
w = rng.normal(size=(2, 5000, 3)); w /= np.linalg.norm(w, axis=-1, keepdims=True)
p = hairjax.HairParams(1.55, jnp.asarray([0.2, 0.4, 0.8]), 0.3, 0.3, 0.035)
h = rng.uniform(-1, 1, 5000)
t = time.perf_counter(); jax.block_until_ready(hairjax.chunked(hairjax.bcsdf, chunk=4096)(p, w[0], w[1], h))
t_f = time.perf_counter() - t
loss = lambda q, a, b, c: hairjax.bcsdf(q, a, b, c).sum()
t = time.perf_counter(); jax.block_until_ready(hairjax.chunked_value_and_grad(loss, p, w[0], w[1], h, chunk=4096))
print(f"{t_f:.2f} {time.perf_counter() - t:.2f}")
"""


def cache_first_calls():
    out_rows = {}
    with tempfile.TemporaryDirectory() as cache:
        for label in ("empty cache", "cache from the first process"):
            out = subprocess.run(
                [sys.executable, "-c", _FIRST_CALL, cache], capture_output=True, text=True, check=True
            )
            t_f, t_g = out.stdout.split()[-2:]
            print(f"  {label:<30} first chunked forward {t_f} s, first chunked_value_and_grad {t_g} s")
            out_rows[label] = {
                "first_chunked_forward_s": float(t_f),
                "first_chunked_value_and_grad_s": float(t_g),
            }
    return out_rows


def faults(rounds):
    n = 1 << 20
    wo, wi, h = pairs(n)
    run = hairjax.chunked(hairjax.bcsdf)
    jax.block_until_ready(run(PARAMS, wo, wi, h))
    rows = []
    for _ in range(rounds):
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0 = time.perf_counter()
        jax.block_until_ready(run(PARAMS, wo, wi, h))
        dt = time.perf_counter() - t0
        rows.append((dt / n * 1e9, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0))
    for ns, flt in rows:
        print(f"  {ns:6.2f} ns per pair, {flt:5d} minor page faults")
    ts = [r[0] for r in rows]
    print(
        f"  fastest {min(ts):.2f}, median {np.median(ts):.2f} ns per pair; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')!r}"
    )
    return {
        "pairs": n,
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
        "calls": [{"ns_per_pair": ns, "minor_page_faults": flt} for ns, flt in rows],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the back-to-back timing (fastest kept)")
    ap.add_argument(
        "--fault-calls", type=int, default=15, help="chunked forward calls in the page-fault table"
    )
    ap.add_argument(
        "--skip-cache", action="store_true", help="skip the two subprocesses of the cache measurement"
    )
    args = ap.parse_args()
    print(f"hairjax {hairjax.__version__}, jax {jax.__version__}, {os.cpu_count()} CPU cores")
    record = {}
    print("1. back-to-back calls of one compiled forward program (100 in a row, fastest of --rounds):")
    record["back_to_back"] = [back_to_back(n, args.rounds) for n in (1 << 12, 1 << 18)]
    if not args.skip_cache:
        print("2. first calls in a fresh process (chunk = 4096, 5000 pairs):")
        record["persistent_cache"] = cache_first_calls()
    print("3. chunked forward on 2^20 pairs: time and minor page faults per call:")
    record["page_faults"] = faults(args.fault_calls)
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
