"""The speed table of ``bench_bcsdf.py`` on an accelerator, when JAX sees one.

Times, on JAX's default device when it is a GPU (or another accelerator), the call paths the
CPU table compares: ``jax.jit(bcsdf)`` on all pairs, ``jax.jit(jax.grad(sum(bcsdf)))``, the
closed-form gradient, ``compat.mitsuba_eval``, ``hairjax.chunked(bcsdf)`` (one call there: its
chunk sizes are CPU cache sizes) and ``bcsdf_far`` at its default order, and Mitsuba 3's
``cuda_ad_rgb`` ``hair`` eval on the same pairs when that variant loads. With no accelerator
it says so, times nothing and exits 0. The library's CPU-only tuning (512-bit vectors, the
YNNPACK option, chunk and block sizes) does not apply off CPU (``hairjax.compiler_options``
returns ``{}`` there, ``hairjax._chunked._default_chunk`` one call).

Run::

    python experiments/benchmarks/bench_device.py [--n 1000000] [--reps 10]

Writes ``results/bench_device.json`` (``_results.py``), with the device, also when there is none.
"""

import argparse
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import hairjax
from hairjax import compat

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import _results  # noqa: E402

PARAMS = dict(eta=1.55, sigma_a=(0.2, 0.4, 0.8), beta_m=0.3, beta_n=0.3, alpha_deg=2.0)


def accelerator():
    """JAX's default device if it is not a CPU, else None."""
    device = jax.devices()[0]
    return None if device.platform == "cpu" else device


def fastest(fn, reps):
    jax.block_until_ready(fn())  # compile and warm up
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts))


def pairs(n, seed=0):
    """Mitsuba-frame (wi, wo) with wi.z >= 0, and the same pairs in hairjax's frame with h."""
    rng = np.random.default_rng(seed)
    wi, wo = (v / np.linalg.norm(v, axis=1, keepdims=True) for v in rng.normal(size=(2, n, 3)))
    wi[:, 2] = np.abs(wi[:, 2])
    h = -wi[:, 0] / np.sqrt(wi[:, 0] ** 2 + wi[:, 2] ** 2)
    return wi.astype(np.float32), wo.astype(np.float32), wi[:, [1, 0, 2]], wo[:, [1, 0, 2]], h


def mitsuba_eval_time(wi_m, wo_m, reps):
    """Mitsuba 3's cuda_ad_rgb hair eval, seconds, or the reason it cannot run."""
    try:
        import drjit as dr
        import mitsuba as mi

        mi.set_variant("cuda_ad_rgb")
    except Exception as err:  # noqa: BLE001 - any failure: report it, time nothing
        return None, f"Mitsuba cuda_ad_rgb unavailable ({type(err).__name__}: {err})"
    bsdf = mi.load_dict(
        {
            "type": "hair",
            "sigma_a": {"type": "rgb", "value": list(PARAMS["sigma_a"])},
            "int_ior": PARAMS["eta"],
            "longitudinal_roughness": PARAMS["beta_m"],
            "azimuthal_roughness": PARAMS["beta_n"],
            "scale_tilt": PARAMS["alpha_deg"],
        }
    )
    si = dr.zeros(mi.SurfaceInteraction3f, wi_m.shape[0])
    si.wi = mi.Vector3f(*(np.ascontiguousarray(wi_m[:, k]) for k in range(3)))
    wo_v = mi.Vector3f(*(np.ascontiguousarray(wo_m[:, k]) for k in range(3)))
    dr.eval(si, wo_v)

    def run():
        r = bsdf.eval(mi.BSDFContext(), si, wo_v)
        dr.eval(r)
        dr.sync_thread()

    run()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        ts.append(time.perf_counter() - t0)
    return float(np.min(ts)), None


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=1_000_000, help="direction pairs (default 1e6)")
    ap.add_argument("--far-n", type=int, default=125_000, help="pairs for bcsdf_far")
    ap.add_argument("--reps", type=int, default=10)
    args = ap.parse_args()
    device = accelerator()
    record = {"n": args.n, "device": str(device) if device else None, "rows": []}
    if device is None:
        print(
            f"no accelerator: JAX's devices are {jax.devices()}; nothing timed (bench_bcsdf.py times the CPU)"
        )
        _results.write(__file__, record)
        return
    print(f"device: {device} ({device.device_kind}), jax {jax.__version__}, N = {args.n}")
    wi_m, wo_m, wo, wi, h = pairs(args.n)
    p = hairjax.HairParams.from_degrees(**PARAMS)
    wo_j, wi_j, h_j = (jnp.asarray(x, jnp.float32) for x in (wo, wi, h))
    wim, wom = jnp.asarray(wi_m), jnp.asarray(wo_m)
    forward = jax.jit(hairjax.bcsdf)
    grad = jax.jit(jax.grad(lambda q, a, b, c: hairjax.bcsdf(q, a, b, c).sum()))
    closed = jax.jit(jax.grad(lambda q, a, b, c: hairjax.bcsdf(q, a, b, c, gradient="closed").sum()))
    compat_call = jax.jit(compat.mitsuba_eval)
    chunked = hairjax.chunked(hairjax.bcsdf)
    far = jax.jit(hairjax.bcsdf_far)
    m = min(args.far_n, args.n)
    rows = {
        "jit(bcsdf)": (lambda: forward(p, wo_j, wi_j, h_j), args.n),
        "jit(grad(sum bcsdf))": (lambda: grad(p, wo_j, wi_j, h_j), args.n),
        "jit(grad(sum bcsdf)), gradient='closed'": (lambda: closed(p, wo_j, wi_j, h_j), args.n),
        "jit(compat.mitsuba_eval)": (lambda: compat_call(p, wim, wom), args.n),
        "chunked(bcsdf)": (lambda: chunked(p, wo_j, wi_j, h_j), args.n),
        "jit(bcsdf_far), order 64": (lambda: far(p, wo_j[:m], wi_j[:m]), m),
    }
    mitsuba, reason = mitsuba_eval_time(wi_m, wo_m, args.reps)
    print(f"{'row':<44} {'ns per pair':>12} {'/ Mitsuba':>10}")
    for name, (fn, n) in rows.items():
        ns = fastest(fn, args.reps) / n * 1e9
        ratio = ns / (mitsuba / args.n * 1e9) if mitsuba else None
        record["rows"].append({"row": name, "ns_per_pair": ns, "over_mitsuba": ratio})
        print(f"{name:<44} {ns:>12.2f} {ratio:>10.2f}" if ratio else f"{name:<44} {ns:>12.2f} {'-':>10}")
    if mitsuba:
        print(f"{'Mitsuba 3 cuda_ad_rgb eval':<44} {mitsuba / args.n * 1e9:>12.2f}")
        record["mitsuba_ns_per_pair"] = mitsuba / args.n * 1e9
    else:
        print(reason)
        record["mitsuba"] = reason
    _results.write(__file__, record)


if __name__ == "__main__":
    main()
