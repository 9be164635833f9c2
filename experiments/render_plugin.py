"""hairjax's model inside Mitsuba 3 (hairjax.mitsuba): proofs, speed and an inverse render.

``python experiments/render_plugin.py`` (Mitsuba 3 with llvm_ad_rgb) writes
experiments/results/render_plugin.json and prints:

1. renders of one fiber (experiments/render_check.py's scene and criterion) with the plugin,
   bessel="mitsuba" against hairjax's Mitsuba-I0 prediction and bessel="exact" against the
   exact one, and each against the other prediction (the I0 difference the model predicts);
2. a white furnace: a fiber with sigma_a = 0 in a uniform environment of radiance 1, path
   tracer with one bounce (BSDF sampling and light sampling with MIS: the plugin's sample,
   eval and pdf): every pixel on the fiber is 1 for the exact lobe (the BCSDF integrates to 1);
3. speed: samples per second of the same scene (the swatch of experiments/render_swatch.py,
   path tracer, environment light) with native ``hair`` and with the plugin;
4. gradients: recovering the eumelanin concentration of a small swatch from a rendered target
   (Adam on the L2 image loss, derivatives through Mitsuba's AD into JAX via drjit.wrap).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import render_check as rc  # noqa: E402

PLUGIN = {"bsdf_type": "hairjax", "import": "hairjax.mitsuba"}


def proofs():
    configs = [("brown", "front"), ("blond", "back"), ("smooth", "side"), ("eta_high", "grazing_view")]
    out = {}
    for bessel in ("mitsuba", "exact"):
        records = rc.check(
            "mitsuba",
            configs,
            spp=256,
            rows=40,
            far_spp=4096,
            far_rows=64,
            extra=dict(PLUGIN, bsdf_extra={"bessel": bessel}),
        )
        out[bessel] = [
            dict(
                params=r["params"],
                view=r["view"],
                vs_mitsuba_i0=dict(
                    ok=r["near"]["ok"] and r["far"]["ok"],
                    max_abs_z=r["near"]["max_abs_z"],
                    total_rel=r["near"]["total_rel"],
                    far_rel=r["far"]["rel"],
                ),
                vs_exact=dict(
                    ok=r["near_exact"]["ok"] and r["far_exact"]["ok"],
                    max_abs_z=r["near_exact"]["max_abs_z"],
                    total_rel=r["near_exact"]["total_rel"],
                    far_rel=r["far_exact"]["rel"],
                ),
            )
            for r in records
        ]
    return out


def _swatch_scene(mi, bsdf, *, width, height, spp, integrator, emitter, curves=120, seed=0):
    """A small flat swatch: ``curves`` parallel wavy fibers in a plane, seen at an angle."""
    rng = np.random.default_rng(seed)
    path = os.path.join(tempfile.gettempdir(), f"hairjax-render-plugin-swatch-{curves}-{os.getpid()}.txt")
    lines = []
    for k in range(curves):
        y0 = (k - curves / 2) * 0.04
        phase = rng.uniform(0, 2 * np.pi)
        for x in np.linspace(-3.0, 3.0, 16):
            lines.append(f"{x:.5f} {y0 + 0.05 * np.sin(2.0 * x + phase):.5f} {0.02 * rng.normal():.5f} 0.018")
        lines.append("")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": integrator,
            "sensor": {
                "type": "perspective",
                "fov": 35,
                "to_world": mi.ScalarTransform4f.look_at(
                    origin=[0.0, -5.0, 7.0], target=[0, 0, 0], up=[0, 0, 1]
                ),
                "film": {"type": "hdrfilm", "width": width, "height": height},
                "sampler": {"type": "independent", "sample_count": spp, "seed": seed},
            },
            "swatch": {"type": "bsplinecurve", "filename": path, "bsdf": bsdf},
            "light": emitter,
        }
    )


def _hair(sigma_a, beta_m, beta_n, alpha_deg):
    """Mitsuba hair's parameters (ext_ior 1: eta relative to the medium)."""
    return {
        "int_ior": 1.55,
        "ext_ior": 1.0,
        "sigma_a": {"type": "rgb", "value": list(sigma_a)},
        "longitudinal_roughness": beta_m,
        "azimuthal_roughness": beta_n,
        "scale_tilt": alpha_deg,
    }


SPEED_FIBER = _hair((0.55, 0.9, 1.8), 0.25, 0.3, 2.5)  # the demo's brown hair


def furnace():
    """sigma_a = 0 under a uniform environment of radiance 1: each fiber pixel is int S dw = 1."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import hairjax.mitsuba  # noqa: F401

    base = _hair((0.0, 0.0, 0.0), 0.3, 0.3, 2.0)
    out = {}
    for name, bsdf in (
        ("native hair", dict(base, type="hair")),
        ("hairjax, bessel=mitsuba", dict(base, type="hairjax", bessel="mitsuba")),
        ("hairjax, bessel=exact", dict(base, type="hairjax", bessel="exact")),
    ):
        for label, integrator in (
            ("MIS", {"type": "path", "max_depth": 2}),
            ("BSDF sampling", {"type": "path", "max_depth": 2}),
        ):
            if label != "MIS" and not name.startswith("hairjax, bessel=exact"):
                continue
            scene = _furnace_scene(mi, bsdf, integrator, bsdf_only=label != "MIS")
            image = np.asarray(mi.render(scene, spp=256), dtype=np.float64)[..., :3]
            alpha = _coverage(mi, scene)
            fiber = image[alpha > 0.999]
            out[f"{name} ({label})"] = dict(
                mean=float(fiber.mean()), se=float(fiber.std() / np.sqrt(fiber.size)), pixels=int(len(fiber))
            )
    return out


def _furnace_scene(mi, bsdf, integrator, *, bsdf_only):
    path = os.path.join(tempfile.gettempdir(), f"hairjax-render-plugin-furnace-{os.getpid()}.txt")
    with open(path, "w") as f:
        f.write("\n".join(f"{x:.5f} 0 0 0.5" for x in np.linspace(-8, 8, 9)))
    emitter = {"env": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}}
    if bsdf_only:
        # Light reaches the fiber through BSDF sampling: the environment is almost never chosen
        # for light sampling (a dark distant light takes the selection), so MIS gives the BSDF
        # samples the whole weight.
        emitter["env"]["sampling_weight"] = 1e-6
        emitter["dark"] = {
            "type": "directional",
            "direction": [0, 0, -1],
            "irradiance": {"type": "rgb", "value": 0.0},
        }
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": dict(integrator, hide_emitters=True),
            "sensor": {
                "type": "orthographic",
                "to_world": mi.ScalarTransform4f.look_at(
                    origin=[0.0, 20.0, 6.0], target=[0, 0, 0], up=[1, 0, 0]
                )
                @ mi.ScalarTransform4f.scale([1.5, 1.5, 1.0]),
                "film": {"type": "hdrfilm", "width": 32, "height": 32, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 256},
            },
            "fiber": {"type": "bsplinecurve", "filename": path, "bsdf": bsdf},
            **emitter,
        }
    )


def _coverage(mi, scene):
    """The fraction of each pixel covered by the fiber (a render with a white emitter shape)."""
    import drjit as dr

    sensor = scene.sensors()[0]
    res = sensor.film().size()
    xs, ys = np.meshgrid((np.arange(res[0]) + 0.5) / res[0], (np.arange(res[1]) + 0.5) / res[1])
    cov = np.zeros(xs.size)
    for k in range(16):
        jitter = np.random.default_rng(k).random((2, xs.size)) - 0.5
        ray, _ = sensor.sample_ray(
            0.0,
            0.5,
            mi.Point2f(
                (xs.ravel() + jitter[0] / res[0]).astype(np.float32),
                (ys.ravel() + jitter[1] / res[1]).astype(np.float32),
            ),
            mi.Point2f(0.5, 0.5),
        )
        cov += np.asarray(scene.ray_test(ray), dtype=float)
    dr.sync_thread()
    return (cov / 16).reshape(res[1], res[0])


def speed(rounds=5):
    """Samples per second: native hair and the plugin in the same scene (path tracer, max_depth 4).

    Native hair in the evaluated (wavefront) mode the plugin needs (:func:`hairjax.mitsuba.enable`)
    and the plugin are rendered in interleaved rounds (the machine's load changes over minutes);
    the fastest render of each counts, and each round's time relative to native hair is kept.
    Native hair in Dr.Jit's default symbolic mode is timed in a child process that does not
    import the plugin (the two modes do not mix in one process), just before.
    """
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import hairjax.mitsuba  # noqa: F401

    base = SPEED_FIBER
    env = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}
    width, height, spp = 128, 96, 16
    symbolic_times = _native_symbolic(rounds)
    cases = {  # name: (bsdf, symbolic mode)
        "native hair (evaluated mode)": (dict(base, type="hair"), False),
        "hairjax, bessel=mitsuba": (dict(base, type="hairjax", bessel="mitsuba"), False),
        "hairjax, bessel=exact": (dict(base, type="hairjax", bessel="exact"), False),
    }

    def mode(symbolic):
        dr.set_flag(dr.JitFlag.SymbolicLoops, symbolic)
        dr.set_flag(dr.JitFlag.SymbolicCalls, symbolic)

    scenes = {}
    for name, (bsdf, symbolic) in cases.items():
        mode(symbolic)
        scenes[name] = _swatch_scene(
            mi,
            bsdf,
            width=width,
            height=height,
            spp=spp,
            integrator={"type": "path", "max_depth": 4},
            emitter=env,
        )
        for k in range(3):  # compile: Dr.Jit's kernels, and the plugin's JAX programs per wavefront bucket
            dr.eval(mi.render(scenes[name], spp=spp, seed=100 + k))
    times = {name: [] for name in cases}
    for r in range(rounds):
        for name, (_, symbolic) in cases.items():
            mode(symbolic)
            t0 = time.perf_counter()
            image = mi.render(scenes[name], spp=spp, seed=r + 1)
            dr.eval(image)
            dr.sync_thread()
            times[name].append(time.perf_counter() - t0)
    mode(False)
    samples = width * height * spp
    first = next(iter(cases))
    out = {
        "native hair (symbolic mode, separate process)": dict(
            best_seconds=min(symbolic_times),
            samples_per_second=samples / min(symbolic_times),
            samples=samples,
        )
    }
    for name, t in times.items():
        out[name] = dict(
            best_seconds=min(t),
            samples_per_second=samples / min(t),
            samples=samples,
            time_ratio_to_native_per_round=[t[k] / times[first][k] for k in range(rounds)],
        )
    return out


_SYMBOLIC = """
import sys, time, json
sys.path.insert(0, {here!r})
import drjit as dr, mitsuba as mi
mi.set_variant("llvm_ad_rgb")
import render_plugin as rp
bsdf = {bsdf!r}
scene = rp._swatch_scene(mi, bsdf, width=128, height=96, spp=16,
                         integrator={{"type": "path", "max_depth": 4}},
                         emitter={{"type": "constant", "radiance": {{"type": "rgb", "value": 1.0}}}})
for k in range(3):
    dr.eval(mi.render(scene, spp=16, seed=100 + k))
times = []
for r in range({rounds}):
    t0 = time.perf_counter()
    image = mi.render(scene, spp=16, seed=r + 1)
    dr.eval(image)
    dr.sync_thread()
    times.append(time.perf_counter() - t0)
print(json.dumps(times))
"""


def _native_symbolic(rounds):
    import subprocess

    bsdf = dict(SPEED_FIBER, type="hair")
    code = _SYMBOLIC.format(here=HERE, bsdf=bsdf, rounds=rounds)
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=1800, check=True
    )
    return json.loads(run.stdout.strip().splitlines()[-1])


def inverse(iterations=40, lr=0.05, start=0.5, truth=1.3):
    """Recover eumelanin from a rendered target: Adam on the image L2 loss through the plugin."""
    import drjit as dr
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    import hairjax.mitsuba  # noqa: F401

    def scene(eumelanin):
        bsdf = {
            "type": "hairjax",
            "int_ior": 1.55,
            "ext_ior": 1.0,
            "eumelanin": eumelanin,
            "pheomelanin": 0.2,
            "longitudinal_roughness": 0.3,
            "azimuthal_roughness": 0.3,
            "scale_tilt": 2.0,
            "bessel": "exact",
        }
        light = {
            "type": "directional",
            "direction": [0.3, 0.6, -1.0],
            "irradiance": {"type": "rgb", "value": 3.0},
        }
        return _swatch_scene(
            mi,
            bsdf,
            width=48,
            height=36,
            spp=16,
            curves=40,
            integrator={"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            emitter=light,
        )

    target = mi.render(scene(truth), spp=128, seed=1000)
    dr.eval(target)
    sc = scene(start)
    params = mi.traverse(sc)
    key = "swatch.bsdf.eumelanin"
    opt = mi.ad.Adam(lr=lr)
    opt[key] = params[key]
    params.update(opt)
    history = []
    for it in range(iterations):
        image = mi.render(sc, params, spp=16, seed=it)
        loss = dr.mean(dr.square(image - target), axis=None)
        dr.backward(loss)
        opt.step()
        opt[key] = dr.clip(opt[key], 0.0, 10.0)
        params.update(opt)
        history.append((float(np.asarray(loss).ravel()[0]), float(np.asarray(params[key]).ravel()[0])))
    return dict(
        truth=truth,
        start=start,
        iterations=iterations,
        lr=lr,
        history=history,
        final=history[-1][1],
        mean_last_10=float(np.mean([h[1] for h in history[-10:]])),
    )


PARTS = ("proofs", "furnace", "speed", "inverse")


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--parts", default=",".join(PARTS), help="comma-separated subset of " + ", ".join(PARTS)
    )
    args = parser.parse_args(argv)
    path = os.path.join(HERE, "results", "render_plugin.json")
    results = {}
    if os.path.exists(path):
        with open(path) as f:
            results = json.load(f)
    for part in args.parts.split(","):
        results[part] = {"proofs": proofs, "furnace": furnace, "speed": speed, "inverse": inverse}[part]()
        with open(path, "w") as f:  # after every part: a later failure keeps the earlier ones
            json.dump(results, f, indent=1)
        if part == "proofs":
            for bessel, rows in results["proofs"].items():
                for r in rows:
                    m, e = r["vs_mitsuba_i0"], r["vs_exact"]
                    m_rel, e_rel = np.abs(m["total_rel"]).max(), np.abs(e["total_rel"]).max()
                    print(
                        f"bessel={bessel:8s} {r['params']:9s} {r['view']:14s} vs Mitsuba-I0 model: "
                        f"ok={m['ok']} max|z| {m['max_abs_z']:.1f} width-int {m_rel:.5f} | vs exact model: "
                        f"ok={e['ok']} max|z| {e['max_abs_z']:.1f} width-int {e_rel:.5f}"
                    )
        elif part == "inverse":
            inv = results["inverse"]
            print(
                f"inverse render: eumelanin {inv['start']} -> {inv['final']:.4f} (truth {inv['truth']}; "
                f"mean of the last 10 iterations {inv['mean_last_10']:.4f})"
            )
        else:
            print(f"{part}:", json.dumps(results[part], indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
