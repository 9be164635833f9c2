"""Time to the first value, each in a fresh Python process: hairjax against Mitsuba 3.

"Empty caches" means a new, empty HOME for the child process: hairjax's persistent compilation
cache (~/.cache/hairjax/jax) and Dr.Jit's kernel cache (~/.drjit) both live there, so neither
side finds anything compiled before. The "warm" rows run the same child a second time with the
same HOME, as a second run on the user's machine would. Each child prints its own clock from the start of
the interpreter's work (before any import) to the first value on the host; the parent adds
nothing of its own. The fastest of ``repeats`` runs (each in a new HOME) is reported.
"""

import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")

HAIRJAX_FIRST = """
import time
t0 = time.perf_counter()
import jax, jax.numpy as jnp
t1 = time.perf_counter()
import hairjax
t2 = time.perf_counter()
p = hairjax.HairParams(eta=1.55, sigma_a=[0.2, 0.4, 0.8], beta_m=0.3, beta_n=0.3, alpha=0.035)
v = hairjax.bcsdf(p, jnp.array([0.6, 0.8, 0.0]), jnp.array([-0.6, 0.0, 0.8]), 0.3)
v = [float(x) for x in v]
t3 = time.perf_counter()
print("TIMES", t3 - t0, t1 - t0, t2 - t1, t3 - t2)
"""

MITSUBA_FIRST = """
import time
t0 = time.perf_counter()
import drjit as dr
import mitsuba as mi
mi.set_variant("llvm_ad_rgb")
t1 = time.perf_counter()
bsdf = mi.load_dict({"type": "hair", "sigma_a": {"type": "rgb", "value": [0.2, 0.4, 0.8]},
                     "int_ior": 1.55, "longitudinal_roughness": 0.3, "azimuthal_roughness": 0.3,
                     "scale_tilt": 2.0})
si = dr.zeros(mi.SurfaceInteraction3f, 1)
si.wi = mi.Vector3f(0.8, 0.6, 0.0)
v = bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(0.0, -0.6, 0.8))
v = [float(v.x[0]), float(v.y[0]), float(v.z[0])]
t2 = time.perf_counter()
print("TIMES", t2 - t0, t1 - t0, 0.0, t2 - t1)
"""


def _child_env(home):
    env = dict(os.environ, HOME=home, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    for k in ("JAX_COMPILATION_CACHE_DIR", "HAIRJAX_CACHE"):
        env.pop(k, None)
    return env


def _run(code, home):
    out = subprocess.run(
        [sys.executable, "-c", code], env=_child_env(home), capture_output=True, text=True, timeout=600
    )
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("TIMES")]
    if out.returncode != 0 or not lines:
        raise RuntimeError(f"child failed (rc {out.returncode}): {out.stderr.strip()[-400:]}")
    total, imports, package, first = (float(x) for x in lines[-1].split()[1:])
    return {"total_s": total, "import_s": imports, "package_import_s": package, "first_value_s": first}


def _demo(home):
    """Wall time of ``hairjax demo`` (the installed command's module, run as ``python -m``)."""
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "hairjax.cli", "demo"], env=_child_env(home), capture_output=True, text=True
    )
    if out.returncode != 0:
        raise RuntimeError(f"hairjax demo failed (rc {out.returncode}): {out.stderr.strip()[-400:]}")
    return {"total_s": time.perf_counter() - t0}


def _cold_and_warm(fn, repeats):
    """The fastest cold run (new HOME each) and the fastest warm run (second run in that HOME)."""
    cold, warm = [], []
    for _ in range(repeats):
        home = tempfile.mkdtemp(prefix="hairjax-first-use-")
        try:
            cold.append(fn(home))
            warm.append(fn(home))
        finally:
            shutil.rmtree(home, ignore_errors=True)
    best = lambda runs: min(runs, key=lambda r: r["total_s"])  # noqa: E731
    return best(cold), best(warm)


def measure(repeats=3, mitsuba=True, demo=True):
    """The first-use rows: {name: {"total_s", ...}} and the two target ratios against Mitsuba."""
    rows = {}
    rows["hairjax import + first bcsdf, empty caches"], rows["hairjax import + first bcsdf, warm cache"] = (
        _cold_and_warm(lambda home: _run(HAIRJAX_FIRST, home), repeats)
    )
    if mitsuba:
        (
            rows["Mitsuba import + first hair eval, empty caches"],
            rows["Mitsuba import + first hair eval, warm"],
        ) = _cold_and_warm(lambda home: _run(MITSUBA_FIRST, home), repeats)
    if demo:
        rows["hairjax demo, empty caches"], rows["hairjax demo, warm cache"] = _cold_and_warm(_demo, 1)
    unit = rows.get("Mitsuba import + first hair eval, empty caches", {}).get("total_s")
    ratios = {}
    if unit:
        ratios["first bcsdf / Mitsuba first eval (target <= 3)"] = (
            rows["hairjax import + first bcsdf, empty caches"]["total_s"] / unit
        )
        if demo:
            ratios["cold demo / Mitsuba first eval (target <= 20)"] = (
                rows["hairjax demo, empty caches"]["total_s"] / unit
            )
    return rows, ratios


def report(rows, ratios):
    print("\nfirst use (fresh processes; fastest of the runs; seconds)")
    print(f"  {'':<52} {'total':>7} {'imports':>8} {'hairjax':>8} {'1st value':>9}")
    for name, r in rows.items():
        parts = [r.get(k) for k in ("import_s", "package_import_s", "first_value_s")]
        cells = " ".join(f"{x:>8.2f}" if x is not None else f"{'':>8}" for x in parts)
        print(f"  {name:<52} {r['total_s']:>7.2f} {cells}")
    for name, value in ratios.items():
        print(f"  {name}: {value:.1f}")
