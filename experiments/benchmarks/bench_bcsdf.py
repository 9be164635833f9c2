"""Throughput of hairjax's BCSDF against Mitsuba 3's ``hair`` plugin and a plain NumPy baseline.

All three evaluate the same model (Chiang 2016 as Mitsuba implements it) on the same N direction
pairs, in one process, so the printed ratios are meaningful even though absolute times drift on a
shared machine (by up to 1.5x within an hour on a shared 2-core VM; docs/performance.md).

Run by hand (nothing here is asserted in a test)::

    python experiments/benchmarks/bench_bcsdf.py                 # 1e6 pairs, float32 + float64
    python experiments/benchmarks/bench_bcsdf.py --n 200000 --reps 3
    python experiments/benchmarks/bench_bcsdf.py --wide           # XLA_FLAGS=--xla_cpu_prefer_vector_width=512
    python experiments/benchmarks/bench_bcsdf.py --n 1000000 --no-far --no-numpy --dtypes float32 --interleaved 20
                                                                  # + the target ratios from alternating rounds
    python experiments/benchmarks/bench_bcsdf.py --n 100000 --no-far --no-numpy --dtypes float32 --reps 1 --first-use 3
                                                                  # + first value in fresh processes, empty caches

Rows (ns per evaluation = time / N; one evaluation = one direction pair, all 3 RGB channels):
  hairjax bcsdf (near field, h from the Mitsuba frame) forward and gradient w.r.t. all five
  parameters (eta, sigma_a[3], beta_m, beta_n, alpha), longitudinal="mitsuba" (Mitsuba's
  Bessel approximation, the like-for-like row) and the default "exact";
  the default bcsdf through hairjax.chunked (--chunk pairs per compiled call; its gradient through
  hairjax.chunked_value_and_grad, --grad-chunk pairs), the way to run large batches (docs/performance.md),
  compiled with hairjax.compiler_options() (512-bit vectors on CPU) as the library does, and the
  same forward compiled with XLA's default options ("XLA default options");
  the gradient with gradient="closed" (the closed-form parameter adjoint), in one call and
  chunked, and bcsdf_value_and_grad (value and gradient of sum(S) in one pass), chunked;
  hairjax bcsdf_far (default: 64-node quadrature over h), forward and gradient, in chunks, on the
  first --far-n pairs;
  Mitsuba llvm_ad_rgb eval (kernel only, data already on the Dr.Jit side) and its AD gradient;
  the NumPy baseline (``numpy_baseline.py``) forward, and its gradient by forward differences.
jit compile times are reported separately; timed calls use the compiled executable.
The raw figures (rows, ratios, agreement, every interleaved round) and the machine are written
to ``results/bench_bcsdf.json`` (``_results.py``).
"""

import argparse
import os
import sys
import time

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--n", type=int, default=1_000_000, help="direction pairs (default 1e6)")
ap.add_argument(
    "--reps",
    type=int,
    default=5,
    help="timed repetitions; the fastest is reported (noise on a shared machine only adds time)",
)
ap.add_argument("--dtypes", default="float32,float64")
ap.add_argument(
    "--far-n",
    type=int,
    default=125_000,
    help="pairs for bcsdf_far (default 1.25e5: 64 nodes each make it ~60x the near-field work; "
    "--far-n 1000000 for the full set)",
)
ap.add_argument("--far-chunk", type=int, default=62_500, help="pairs per bcsdf_far call (memory bound)")
ap.add_argument(
    "--chunk",
    type=int,
    default=None,
    help="pairs per call for the hairjax.chunked forward row (default: the library's, 2^18 float32 / 2^17 float64)",
)
ap.add_argument(
    "--grad-chunk",
    type=int,
    default=None,
    help="pairs per call for hairjax.chunked_value_and_grad (default: the library's, 2^16 / 2^15 in blocks of 2^15 / 2^14)",
)
ap.add_argument("--no-far", action="store_true")
ap.add_argument("--no-numpy", action="store_true")
ap.add_argument(
    "--wide", action="store_true", help="set XLA_FLAGS=--xla_cpu_prefer_vector_width=512 before JAX starts"
)
ap.add_argument(
    "--interleaved",
    type=int,
    default=0,
    metavar="ROUNDS",
    help="also time Mitsuba and hairjax's chunked forward and closed gradient (float32) in ROUNDS alternating rounds "
    "(fastest of 3 calls each) and print the three target ratios per round (robust to the host's load drifting "
    "between the rows)",
)
ap.add_argument(
    "--first-use",
    type=int,
    default=0,
    metavar="RUNS",
    help="also time the first value in fresh processes with empty caches (hairjax, Mitsuba, `hairjax demo`), "
    "the fastest of RUNS (_first_use.py)",
)
args = ap.parse_args()
if args.wide:
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_prefer_vector_width=512").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)

import hairjax  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(HERE, "..", "..", "tests"))
import _first_use  # noqa: E402
import _results  # noqa: E402
import numpy_baseline  # noqa: E402

try:
    import peers  # noqa: E402

    HAVE_MITSUBA = "llvm_ad_rgb" in peers.mitsuba_variants()
except Exception:  # noqa: BLE001
    HAVE_MITSUBA = False

try:
    from hairjax import compat  # noqa: E402

    HAVE_COMPAT = hasattr(compat, "mitsuba_eval")
except ImportError:
    HAVE_COMPAT = False

PARAMS = dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.3, beta_n=0.3, alpha_deg=2.0)


def mitsuba_pairs(n, seed=0):
    """(wi, wo) in Mitsuba's frame, wi.z >= 0 (there gamma_i = asin h, the hairjax model)."""
    rng = np.random.default_rng(seed)
    wi = rng.normal(size=(n, 3))
    wo = rng.normal(size=(n, 3))
    wi /= np.linalg.norm(wi, axis=1, keepdims=True)
    wo /= np.linalg.norm(wo, axis=1, keepdims=True)
    wi[:, 2] = np.abs(wi[:, 2])
    return wi, wo


def to_hairjax(wi_m, wo_m):
    """Mitsuba frame (y = tangent) -> pbrt frame (x = tangent); Mitsuba's wi is hairjax's wo."""
    perm = [1, 0, 2]
    h = -wi_m[:, 0] / np.sqrt(wi_m[:, 0] ** 2 + wi_m[:, 2] ** 2)
    return wi_m[:, perm], wo_m[:, perm], h


def hair_params(dtype):
    p = PARAMS
    return hairjax.HairParams(
        jnp.asarray(p["eta"], dtype),
        jnp.asarray(p["sigma_a"], dtype),
        jnp.asarray(p["beta_m"], dtype),
        jnp.asarray(p["beta_n"], dtype),
        jnp.asarray(np.deg2rad(p["alpha_deg"]), dtype),
    )


def best_time(fn, reps, warm_up=True):
    if warm_up:
        fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts))


def compiled(fn, *example):
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(*example).compile()
    return c, time.perf_counter() - t0


def _sum_loss(prm, a, b, c):
    return hairjax.bcsdf(prm, a, b, c).sum()


def _sum_loss_closed(prm, a, b, c):
    return hairjax.bcsdf(prm, a, b, c, gradient="closed").sum()


_fused = jax.jit(hairjax.bcsdf_value_and_grad, compiler_options=hairjax.compiler_options())


def chunked_fused(params, wo, wi, h, chunk):
    """bcsdf_value_and_grad (cotangent ones) over chunks: values concatenated, gradients summed."""
    wo, wi, h = (np.asarray(x) for x in (wo, wi, h))  # host views: slicing is free
    values, grad = [], None
    for i in range(0, wo.shape[0], chunk):
        s, g = _fused(params, wo[i : i + chunk], wi[i : i + chunk], h[i : i + chunk])
        values.append(s)
        grad = g if grad is None else jax.tree.map(jnp.add, grad, g)
    return jnp.concatenate(values), grad


def bench_hairjax(dtype, wo, wi, h, n, reps, rows, wi_m, wo_m):
    params = hair_params(dtype)
    wo_j, wi_j, h_j = (jnp.asarray(x, dtype) for x in (wo, wi, h))
    out = {}
    if HAVE_COMPAT:
        # Mitsuba's own convention and frame, through hairjax.compat (the like-for-like row).
        wim, wom = jnp.asarray(wi_m, dtype), jnp.asarray(wo_m, dtype)
        fwd = lambda prm, a, b: compat.mitsuba_eval(prm, a, b, bessel="mitsuba")  # noqa: E731
        loss = lambda prm, a, b: compat.mitsuba_eval(prm, a, b, bessel="mitsuba").sum()  # noqa: E731
        f, tc_f = compiled(fwd, params, wim, wom)
        g, tc_g = compiled(jax.grad(loss), params, wim, wom)
        t_f = best_time(lambda: f(params, wim, wom).block_until_ready(), reps)
        t_g = best_time(lambda: jax.block_until_ready(g(params, wim, wom)), reps)
        rows.append(("hairjax compat.mitsuba_eval[mitsuba] forward", dtype, t_f / n * 1e9, tc_f))
        rows.append(("hairjax compat.mitsuba_eval[mitsuba] grad(5 params)", dtype, t_g / n * 1e9, tc_g))
        out["compat.mitsuba_eval"] = (t_f / n, t_g / n)
        out["values_compat"] = np.asarray(f(params, wim, wom), np.float64)
    for longitudinal in ("mitsuba", "exact"):
        fwd = lambda prm, a, b, c, L=longitudinal: hairjax.bcsdf(prm, a, b, c, longitudinal=L)  # noqa: E731
        loss = lambda prm, a, b, c, L=longitudinal: hairjax.bcsdf(prm, a, b, c, longitudinal=L).sum()  # noqa: E731
        f, tc_f = compiled(fwd, params, wo_j, wi_j, h_j)
        g, tc_g = compiled(jax.grad(loss), params, wo_j, wi_j, h_j)
        t_f = best_time(lambda: f(params, wo_j, wi_j, h_j).block_until_ready(), reps)
        t_g = best_time(lambda: jax.block_until_ready(g(params, wo_j, wi_j, h_j)), reps)
        key = f"bcsdf[{longitudinal}]"
        rows.append((f"hairjax {key} forward", dtype, t_f / n * 1e9, tc_f))
        rows.append((f"hairjax {key} grad(5 params)", dtype, t_g / n * 1e9, tc_g))
        out[key] = (t_f / n, t_g / n)
        if longitudinal == "exact":
            g, tc_g = compiled(jax.grad(_sum_loss_closed), params, wo_j, wi_j, h_j)
            t_g = best_time(lambda: jax.block_until_ready(g(params, wo_j, wi_j, h_j)), reps)
            rows.append(
                ("hairjax bcsdf[exact] grad(5 params), gradient='closed'", dtype, t_g / n * 1e9, tc_g)
            )
            out["bcsdf[exact] closed"] = (t_f / n, t_g / n)
        if longitudinal == "mitsuba":
            out["values"] = np.asarray(f(params, wo_j, wi_j, h_j), np.float64)
            out["grad"] = g(params, wo_j, wi_j, h_j)
    # The same default model in cache-sized compiled calls (hairjax.chunked, docs/performance.md);
    # compile time here is the first call (both chunk shapes), not a separate lower/compile.
    chunk = args.chunk
    run_c = hairjax.chunked(hairjax.bcsdf, chunk=chunk)
    t0 = time.perf_counter()
    jax.block_until_ready(run_c(params, wo_j, wi_j, h_j))
    tc_f = time.perf_counter() - t0
    loss_c = _sum_loss
    t0 = time.perf_counter()
    jax.block_until_ready(
        hairjax.chunked_value_and_grad(loss_c, params, wo_j, wi_j, h_j, chunk=args.grad_chunk)
    )
    tc_g = time.perf_counter() - t0
    t_f = best_time(lambda: run_c(params, wo_j, wi_j, h_j).block_until_ready(), reps)
    t_g = best_time(
        lambda: jax.block_until_ready(
            hairjax.chunked_value_and_grad(loss_c, params, wo_j, wi_j, h_j, chunk=args.grad_chunk)
        ),
        reps,
    )
    key = "chunked"
    rows.append((f"hairjax chunked[{chunk or 'default'}] bcsdf[exact] forward", dtype, t_f / n * 1e9, tc_f))
    rows.append(
        (
            f"hairjax chunked[{args.grad_chunk or 'default'}] bcsdf[exact] grad(5 params)",
            dtype,
            t_g / n * 1e9,
            tc_g,
        )
    )
    out[key] = (t_f / n, t_g / n)
    t_fwd = t_f
    # The chunked drivers compile with hairjax.compiler_options() (512-bit vectors on CPU);
    # the same forward compiled with XLA's default options, for comparison.
    run_d = hairjax.chunked(hairjax.bcsdf, chunk=chunk, compiler_options={})
    t0 = time.perf_counter()
    jax.block_until_ready(run_d(params, wo_j, wi_j, h_j))
    tc_d = time.perf_counter() - t0
    t_d = best_time(lambda: run_d(params, wo_j, wi_j, h_j).block_until_ready(), reps)
    rows.append(
        (
            f"hairjax chunked[{chunk or 'default'}] bcsdf[exact] forward, XLA default options",
            dtype,
            t_d / n * 1e9,
            tc_d,
        )
    )
    out["chunked, XLA defaults"] = (t_d / n, None)  # forward only
    # The library's gradient chunk: 2^16 float32 pairs per call in two blocks of 2^15, the
    # closed-form adjoint's best block (20-25 % faster than 2^16, ~2x faster than 2^18;
    # bench_gradient_chunks.py, docs/performance.md).
    grad_chunk = args.grad_chunk or hairjax._chunked._default_chunk(hairjax._tuning.GRADIENT_CHUNK, (wo_j,))
    vg = lambda: hairjax.chunked_value_and_grad(_sum_loss_closed, params, wo_j, wi_j, h_j, chunk=grad_chunk)  # noqa: E731
    t0 = time.perf_counter()
    jax.block_until_ready(vg())
    tc_g = time.perf_counter() - t0
    t_g = best_time(lambda: jax.block_until_ready(vg()), reps)
    rows.append(
        (
            f"hairjax chunked[{grad_chunk}] bcsdf[exact] grad(5 params), gradient='closed'",
            dtype,
            t_g / n * 1e9,
            tc_g,
        )
    )
    out["chunked closed"] = (t_fwd / n, t_g / n)
    # bcsdf_value_and_grad in calls of the gradient's block size (one block per call).
    fused_chunk = args.grad_chunk or hairjax._chunked._default_chunk(hairjax._tuning.GRADIENT_BLOCK, (wo_j,))
    t0 = time.perf_counter()
    jax.block_until_ready(chunked_fused(params, wo_j, wi_j, h_j, fused_chunk))
    tc_g = time.perf_counter() - t0
    t_g = best_time(lambda: jax.block_until_ready(chunked_fused(params, wo_j, wi_j, h_j, fused_chunk)), reps)
    rows.append(
        (f"hairjax chunked[{fused_chunk}] bcsdf_value_and_grad (5 params)", dtype, t_g / n * 1e9, tc_g)
    )
    out["chunked fused"] = (t_fwd / n, t_g / n)
    if not args.no_far:
        m = args.far_chunk
        chunks = max(1, min(n, args.far_n) // m)
        wo_c, wi_c = wo_j[:m], wi_j[:m]
        fwd = lambda prm, a, b: hairjax.bcsdf_far(prm, a, b)  # noqa: E731
        loss = lambda prm, a, b: hairjax.bcsdf_far(prm, a, b).sum()  # noqa: E731
        f, tc_f = compiled(fwd, params, wo_c, wi_c)
        g, tc_g = compiled(jax.grad(loss), params, wo_c, wi_c)
        parts = [(wo_j[i * m : (i + 1) * m], wi_j[i * m : (i + 1) * m]) for i in range(chunks)]

        def run_f():
            jax.block_until_ready([f(params, a, b) for a, b in parts])

        def run_g():
            jax.block_until_ready([g(params, a, b) for a, b in parts])

        nn = chunks * m
        t_f, t_g = best_time(run_f, reps), best_time(run_g, reps)
        rows.append(("hairjax bcsdf_far[quadrature 64] forward", dtype, t_f / nn * 1e9, tc_f))
        rows.append(("hairjax bcsdf_far[quadrature 64] grad(5 params)", dtype, t_g / nn * 1e9, tc_g))
        out["far"] = (t_f / nn, t_g / nn)
    return out


def _mitsuba_runners(mi, dr, wi_m, wo_m):
    """Mitsuba's eval and its AD gradient w.r.t. the five parameters, as timed calls (inside its variant)."""
    bsdf = mi.load_dict(peers._bsdf_dict(**PARAMS))
    si = peers._si(mi, dr, wi_m.astype(np.float32))
    wo_v = peers._vec(mi, wo_m.astype(np.float32))
    dr.eval(si, wo_v)
    ctx = mi.BSDFContext()
    params = mi.traverse(bsdf)

    def run_f():
        r = bsdf.eval(ctx, si, wo_v)
        dr.eval(r)
        dr.sync_thread()
        return r

    def run_g():
        for key in peers._GRAD_KEYS.values():
            x = params[key]
            dr.enable_grad(x)
            params[key] = x
        params.update()
        val = bsdf.eval(ctx, si, wo_v)
        dr.backward(dr.sum(val.x + val.y + val.z))
        gs = [dr.grad(params[k]) for k in peers._GRAD_KEYS.values()]
        dr.eval(*gs)
        dr.sync_thread()
        return gs

    return run_f, run_g


def bench_mitsuba(wi_m, wo_m, n, reps, rows):
    import drjit as dr

    with peers._variant("llvm_ad_rgb") as mi:
        run_f, run_g = _mitsuba_runners(mi, dr, wi_m, wo_m)
        t0 = time.perf_counter()
        values = np.asarray(run_f(), np.float64).reshape(3, -1).T
        tc_f = time.perf_counter() - t0
        t_f = best_time(run_f, reps)
        t0 = time.perf_counter()
        run_g()
        tc_g = time.perf_counter() - t0
        t_g = best_time(run_g, reps)
    rows.append(("Mitsuba 3 llvm_ad_rgb eval", "float32", t_f / n * 1e9, tc_f))
    rows.append(("Mitsuba 3 llvm_ad_rgb grad(5 params)", "float32", t_g / n * 1e9, tc_g))
    return t_f / n, t_g / n, values


def interleaved_targets(wi_m, wo_m, wo, wi, h, n, rounds):
    """The speed targets from ``rounds`` rounds that time Mitsuba and hairjax (float32: the
    library's chunked drivers, and ``bcsdf``, its autodiff gradient and ``compat.mitsuba_eval``
    in one call of a user's own ``jax.jit``) one after the other, the order alternating, so
    that the host's load drifts over both sides of each ratio alike. Prints, per target, the median of the per-round ratios,
    the rounds that meet it, and the ratio of the fastest times. A round's time for each call is
    the fastest of three calls in a row."""
    import drjit as dr

    params = hair_params("float32")
    wo_j, wi_j, h_j = (jnp.asarray(x, "float32") for x in (wo, wi, h))
    wim, wom = jnp.asarray(wi_m, "float32"), jnp.asarray(wo_m, "float32")
    forward = hairjax.chunked(hairjax.bcsdf)
    one_call = jax.jit(hairjax.bcsdf)  # a user's own jit, default options
    one_grad = jax.jit(jax.grad(_sum_loss))
    compat_fn = lambda prm, a, b: compat.mitsuba_eval(prm, a, b)  # noqa: E731
    compat_call = jax.jit(compat_fn)
    compat_chunked = hairjax.chunked(compat_fn)
    with peers._variant("llvm_ad_rgb") as mi:
        # Two plugin instances: after the gradient call its parameters carry AD state, and
        # the same instance's eval is then slower (12.7-13.5 against 9.4-10 ns per pair here).
        mf, _ = _mitsuba_runners(mi, dr, wi_m, wo_m)
        _, mg = _mitsuba_runners(mi, dr, wi_m, wo_m)
        calls = {
            "mitsuba forward": mf,
            "mitsuba grad": mg,
            "hairjax forward": lambda: forward(params, wo_j, wi_j, h_j).block_until_ready(),
            "hairjax grad": lambda: jax.block_until_ready(
                hairjax.chunked_value_and_grad(_sum_loss_closed, params, wo_j, wi_j, h_j)
            ),
            "jit(bcsdf)": lambda: one_call(params, wo_j, wi_j, h_j).block_until_ready(),
            "jit(grad(sum bcsdf))": lambda: jax.block_until_ready(one_grad(params, wo_j, wi_j, h_j)),
            "jit(compat)": lambda: compat_call(params, wim, wom).block_until_ready(),
            "chunked(compat)": lambda: compat_chunked(params, wim, wom).block_until_ready(),
        }
        for f in calls.values():
            f()  # warm-up (compiles)
        ts = {k: [] for k in calls}
        for r in range(rounds):
            items = list(calls.items())
            for k, f in items if r % 2 == 0 else items[::-1]:
                # The fastest of three calls in a row: a single call also measures whatever ran
                # just before it (the other runtime's worker threads spin for a while after their
                # work, and a cold call is slower). In two trial runs with single calls the
                # per-round forward ratio spread over 0.22-2.77. The repeats keep each side warm.
                ts[k].append(best_time(f, 3, warm_up=False))
        # Each side alone again, back to back as in the rows above, for comparison.
        alone = {k: best_time(calls[k], 5) / n * 1e9 for k in ("mitsuba forward", "hairjax forward")}
    ts = {k: np.asarray(v) / n * 1e9 for k, v in ts.items()}
    print(f"\ninterleaved, {rounds} rounds (float32, chunked drivers, ns per pair: fastest / median)")
    for k, v in ts.items():
        print(f"  {k:<16} {v.min():8.1f} / {np.median(v):8.1f}")
    print(
        "  after the rounds, each alone (fastest of 5 in a row): "
        + ", ".join(f"{k} {v:.1f}" for k, v in alone.items())
    )
    targets = (
        ("chunked forward / Mitsuba", ts["hairjax forward"], ts["mitsuba forward"], 1.5),
        ("closed grad / Mitsuba grad", ts["hairjax grad"], ts["mitsuba grad"], 0.4),
        ("closed grad / forward", ts["hairjax grad"], ts["hairjax forward"], 3.0),
        ("jit(bcsdf) / Mitsuba", ts["jit(bcsdf)"], ts["mitsuba forward"], 1.5),
        ("jit(grad) / jit(bcsdf)", ts["jit(grad(sum bcsdf))"], ts["jit(bcsdf)"], 3.0),
        ("jit(compat) / Mitsuba", ts["jit(compat)"], ts["mitsuba forward"], 1.8),
        ("chunked(compat) / Mitsuba", ts["chunked(compat)"], ts["mitsuba forward"], 1.8),
    )
    summary = {}
    for name, a, b, target in targets:
        ratio = a / b
        print(
            f"  {name:<27} median of per-round ratios {np.median(ratio):6.3f}, range {ratio.min():.3f}-{ratio.max():.3f}, "
            f"<= {target} in {int((ratio <= target).sum())} of {rounds} rounds; fastest / fastest {a.min() / b.min():.3f}"
        )
        summary[name] = {
            "target": target,
            "median_ratio": float(np.median(ratio)),
            "rounds_met": int((ratio <= target).sum()),
            "fastest_over_fastest": float(a.min() / b.min()),
        }
    return {"rounds": rounds, "ns_per_pair_per_round": ts, "alone_ns_per_pair": alone, "ratios": summary}


def bench_numpy(wi_m, wo_m, n, reps, rows, dtype):
    w_i, w_o = wi_m.astype(dtype), wo_m.astype(dtype)
    kw = dict(PARAMS, bessel="mitsuba")
    t_f = best_time(lambda: numpy_baseline.hair_eval(w_i, w_o, **kw), max(1, reps // 2))
    t_g = best_time(lambda: numpy_baseline.hair_eval_grad_fd(w_i, w_o, **kw), 1)
    rows.append(("NumPy baseline forward", dtype, t_f / n * 1e9, 0.0))
    rows.append(("NumPy baseline grad (forward differences, 8 evals)", dtype, t_g / n * 1e9, 0.0))
    return t_f / n, t_g / n, numpy_baseline.hair_eval(w_i, w_o, **kw)


def rel_diff(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = np.maximum(np.abs(b), 1e-3 * np.max(np.abs(b)))
    d = np.abs(a - b) / scale
    return float(np.median(d)), float(np.max(d))


def main():
    n, reps = args.n, args.reps
    print(
        f"hairjax {hairjax.__version__}, jax {jax.__version__}, {os.cpu_count()} CPU cores, "
        f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, N = {n}, reps = {reps} (fastest)"
    )
    print(f"parameters: {PARAMS}; Mitsuba available: {HAVE_MITSUBA}")
    wi_m, wo_m = mitsuba_pairs(n)
    wo, wi, h = to_hairjax(wi_m, wo_m)
    rows = []
    mit = bench_mitsuba(wi_m, wo_m, n, reps, rows) if HAVE_MITSUBA else None
    hj = {dt: bench_hairjax(dt, wo, wi, h, n, reps, rows, wi_m, wo_m) for dt in args.dtypes.split(",")}
    npy = {}
    if not args.no_numpy:
        for dt in args.dtypes.split(","):
            npy[dt] = bench_numpy(wi_m, wo_m, n, reps, rows, dt)

    print()
    print(f"{'row':<60} {'dtype':<8} {'ns/eval':>10} {'compile s':>10}")
    for name, dt, ns, tc in rows:
        print(f"{name:<60} {dt:<8} {ns:>10.1f} {tc:>10.2f}")

    record = {
        "n": n,
        "reps": reps,
        "parameters": PARAMS,
        "mitsuba_available": HAVE_MITSUBA,
        "rows": [{"row": name, "dtype": dt, "ns_per_pair": ns, "compile_s": tc} for name, dt, ns, tc in rows],
        "ratios": [],
        "agreement": {},
    }
    print("\nratios (same process, same pairs)")
    for dt, r in hj.items():
        for key in (
            "compat.mitsuba_eval",
            "bcsdf[mitsuba]",
            "bcsdf[exact]",
            "bcsdf[exact] closed",
            "chunked",
            "chunked, XLA defaults",
            "chunked closed",
            "chunked fused",
            "far",
        ):
            if key not in r:
                continue
            tf, tg = r[key]
            record["ratios"].append(
                {
                    "dtype": dt,
                    "row": key,
                    "grad_over_forward": tg / tf if tg else None,
                    "forward_over_mitsuba": tf / mit[0] if mit else None,
                    "grad_over_mitsuba_grad": tg / mit[1] if mit and tg else None,
                    "forward_over_numpy": tf / npy[dt][0] if dt in npy else None,
                }
            )
            line = f"  {dt} {key:<22} grad/forward = " + (f"{tg / tf:5.2f}" if tg else "    -")
            if mit:
                line += f" | forward / Mitsuba = {tf / mit[0]:6.2f} (target <= 2)"
                line += f" | grad / Mitsuba grad = {tg / mit[1]:6.3f} (target <= 0.4)" if tg else ""
            if dt in npy:
                line += f" | forward / NumPy = {tf / npy[dt][0]:6.3f}"
            print(line)
    if mit:
        for dt, r in hj.items():
            if "values_compat" in r:
                record["agreement"][f"compat.mitsuba_eval {dt}"] = rel_diff(r["values_compat"], mit[2])
                print(
                    f"  agreement compat.mitsuba_eval[{dt}, bessel='mitsuba'] vs Mitsuba: median / max relative "
                    "difference = %.2e / %.2e" % rel_diff(r["values_compat"], mit[2])
                )
            record["agreement"][f"bcsdf[mitsuba] {dt}"] = rel_diff(r["values"], mit[2])
            print(
                f"  agreement hairjax[{dt}, longitudinal='mitsuba'] vs Mitsuba: median / max relative difference "
                "= %.2e / %.2e" % rel_diff(r["values"], mit[2])
            )
        for dt, r in npy.items():
            record["agreement"][f"numpy {dt}"] = rel_diff(r[2], mit[2])
            print(
                f"  agreement NumPy[{dt}] vs Mitsuba: median / max relative difference = %.2e / %.2e"
                % rel_diff(r[2], mit[2])
            )
        if "float32" in npy:
            print(f"  NumPy float32 forward / Mitsuba = {npy['float32'][0] / mit[0]:.1f}")
    if args.interleaved and HAVE_MITSUBA:
        record["interleaved"] = interleaved_targets(wi_m, wo_m, wo, wi, h, n, args.interleaved)
    if args.first_use:
        rows_first, ratios_first = _first_use.measure(args.first_use, mitsuba=HAVE_MITSUBA)
        _first_use.report(rows_first, ratios_first)
        record["first_use"] = {"rows": rows_first, "ratios": ratios_first}
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
