"""What a fit looks like: a swatch of hair rendered in Mitsuba 3 and Blender Cycles, beside its lobes.

``python experiments/render_swatch.py`` fits four fibers (the demo's brown hair, and blond,
black and red hair from melanin concentrations), each from simulated goniophotometer lobes
(``hairjax.simulate`` with 1 % noise, then ``hairjax.fit``, as ``hairjax demo`` does); exports
each fit (``hairjax export``, as in experiments/render_check.py); renders a swatch of 300
wavy fibers with each renderer, path-traced with multiple scattering, under one distant light
and a dim environment; and writes docs/figures/render_swatch.png: per fit, the Mitsuba
render, the Cycles render, and hairjax's predicted azimuthal and longitudinal lobes
(``hairjax.plot``). The fits are kept in experiments/results/render_swatch_fits.json
(``--refit`` to redo them).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import render_check as rc  # noqa: E402

FITS = os.path.join(HERE, "results", "render_swatch_fits.json")
FIGURE = os.path.join(rc.REPO, "docs", "figures", "render_swatch.png")

# True fibers: roughness and tilt of the demo's brown hair; pigment from pbrt's melanin scale.
FIBERS = {
    "brown (the demo)": dict(eumelanin=1.3, pheomelanin=0.0),
    "blond": dict(eumelanin=0.3, pheomelanin=0.05),
    "black": dict(eumelanin=8.0, pheomelanin=0.0),
    "red": dict(eumelanin=0.3, pheomelanin=2.0),
}
CURVES, RADIUS = 300, 0.012
WIDTH, HEIGHT = 240, 160
LIGHT_DIRECTION = (0.35, 0.45, -0.82)  # travel direction of the distant light
LIGHT_IRRADIANCE, ENVIRONMENT = 4.0, 0.08


def fit_all():
    """Simulate and fit each fiber; the result dicts (as ``hairjax fit --out`` writes them)."""
    import hairjax
    from hairjax._demo import BROWN_HAIR, BROWN_SCALE

    geometry = hairjax.scan_geometry()
    results = {}
    for name, pigment in FIBERS.items():
        sigma_a = np.asarray(hairjax.sigma_a_from_melanin(pigment["eumelanin"], pigment["pheomelanin"]))
        truth = hairjax.HairParams.from_degrees(**dict(BROWN_HAIR, sigma_a=tuple(float(x) for x in sigma_a)))
        data = hairjax.simulate(truth, geometry, scale=BROWN_SCALE, noise_relative=0.01, seed=0)
        result = hairjax.fit(data, aperture_deg=0.5)
        results[name] = dict(
            result.to_dict(), truth=dict(BROWN_HAIR, sigma_a=sigma_a.tolist()), pigment=pigment
        )
        print(f"{name}: fitted {result.to_dict()['params']}")
    os.makedirs(os.path.dirname(FITS), exist_ok=True)
    with open(FITS, "w") as f:
        json.dump(results, f, indent=1)
    return results


def _fibers(seed=0):
    """Control points (x, y, z, r) of CURVES wavy fibers, side by side and a few deep, in a patch."""
    rng = np.random.default_rng(seed)
    curves = []
    for _ in range(CURVES):
        y0 = rng.uniform(-0.9, 0.9)
        z0 = 2.0 * RADIUS * rng.normal()
        phase, amp = rng.uniform(0, 2 * math.pi), rng.uniform(0.02, 0.05)
        x = np.linspace(-1.3, 1.3, 24)
        y = y0 + amp * np.sin(2.6 * x + phase)
        z = z0 + 0.01 * np.cos(1.7 * x + phase)
        curves.append(np.stack([x, y, z, np.full_like(x, RADIUS)], -1))
    return curves


def _camera():
    """(origin, target, up, vertical field of view in degrees)."""
    return [0.0, -2.4, 2.6], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 28.0


def render_scene(spec, tmp):
    """The child's side: one swatch render (H, W, 3) with the spec's renderer."""
    return _mitsuba(spec, tmp) if spec["renderer"] == "mitsuba" else _cycles(spec, tmp)


def _mitsuba(spec, tmp):
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    path = os.path.join(tmp, "swatch.txt")
    with open(path, "w") as f:
        for c in _fibers():
            f.writelines(f"{x:.6f} {y:.6f} {z:.6f} {r:.6f}\n" for x, y, z, r in c)
            f.write("\n")
    origin, target, up, fov = _camera()
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": spec["depth"]},
            "sensor": {
                "type": "perspective",
                "fov": fov,
                "fov_axis": "y",
                "to_world": mi.ScalarTransform4f.look_at(origin=origin, target=target, up=up),
                "film": {"type": "hdrfilm", "width": WIDTH, "height": HEIGHT, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": spec["spp"]},
            },
            "swatch": {"type": "bsplinecurve", "filename": path, "bsdf": json.loads(spec["export"])},
            "sun": {
                "type": "directional",
                "direction": list(LIGHT_DIRECTION),
                "irradiance": {"type": "rgb", "value": LIGHT_IRRADIANCE},
            },
            "sky": {"type": "constant", "radiance": {"type": "rgb", "value": ENVIRONMENT}},
        }
    )
    return np.asarray(mi.render(scene, spp=spec["spp"], seed=spec.get("seed", 0)), dtype=np.float64)[..., :3]


def _cycles(spec, tmp):
    import bpy
    import mathutils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device, cy.samples, cy.use_denoising, cy.use_adaptive_sampling = "CPU", spec["spp"], False, False
    cy.max_bounces = cy.glossy_bounces = cy.transmission_bounces = spec["depth"] - 1
    cy.pixel_filter_type, cy.filter_width = "BOX", 1.0
    cy.blur_glossy, cy.sample_clamp_indirect, cy.caustics_reflective, cy.caustics_refractive = (
        0.0,
        0.0,
        True,
        True,
    )
    scene.cycles_curves.shape = "THICK"
    scene.render.threads_mode, scene.render.threads = "FIXED", 2
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = (
        WIDTH,
        HEIGHT,
        100,
    )
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = ENVIRONMENT
    scene.world = world

    fibers = _fibers()
    curves = bpy.data.hair_curves.new("swatch")
    curves.add_curves([len(c) for c in fibers])
    points = np.concatenate(fibers)
    for k, (x, y, z, r) in enumerate(points):
        curves.points[k].position = (float(x), float(y), float(z))
        curves.points[k].radius = float(r)
    obj = bpy.data.objects.new("swatch", curves)
    scene.collection.objects.link(obj)
    namespace = {}
    exec(spec["export"], namespace)  # the snippet `hairjax export --to blender` wrote
    curves.materials.append(namespace["mat"])

    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy, sun.angle = LIGHT_IRRADIANCE, 0.0
    sun_object = bpy.data.objects.new("sun", sun)
    scene.collection.objects.link(sun_object)
    sun_object.rotation_euler = (
        mathutils.Vector([-c for c in LIGHT_DIRECTION]).to_track_quat("Z", "Y").to_euler()
    )

    origin, target, up, fov = _camera()
    camera = bpy.data.cameras.new("camera")
    camera.sensor_fit, camera.angle_y = "VERTICAL", math.radians(fov)
    camera_object = bpy.data.objects.new("camera", camera)
    scene.collection.objects.link(camera_object)
    direction = mathutils.Vector(target) - mathutils.Vector(origin)
    camera_object.location = origin
    camera_object.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    scene.camera = camera_object

    path = os.path.join(tmp, "swatch.exr")
    scene.render.image_settings.file_format, scene.render.image_settings.color_depth = "OPEN_EXR", "32"
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path)
    pixels = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], 4)[::-1, :, :3]
    bpy.data.images.remove(img)
    return pixels


def _srgb(linear, exposure):
    x = np.clip(linear * exposure, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def figure(results, renders):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hairjax import plot
    from hairjax.io import params_from_result

    names = list(results)
    fig = plt.figure(figsize=(13.0, 2.9 * len(names)))
    exposure = 1.0 / max(np.percentile(renders[("mitsuba", names[0])], 99.5), 1e-6)
    for i, name in enumerate(names):
        params, _ = params_from_result(results[name])
        for j, renderer in enumerate(("mitsuba", "cycles")):
            ax = fig.add_subplot(len(names), 4, 4 * i + j + 1)
            image = renders.get((renderer, name))
            if image is None:
                ax.text(0.5, 0.5, f"{renderer}: not installed", ha="center", va="center")
            else:
                ax.imshow(_srgb(image, exposure))
            ax.set_axis_off()
            label = "Mitsuba 3 (hair)" if renderer == "mitsuba" else "Cycles (Principled Hair, Chiang)"
            ax.set_title(f"{name}: {label}", fontsize=8)
        ax = fig.add_subplot(len(names), 4, 4 * i + 3, projection="polar")
        plot.azimuthal_lobes(params, math.radians(30.0), ax=ax, rscale="sqrt")
        ax.set_title("azimuthal lobes (far field)", fontsize=7)
        ax = fig.add_subplot(len(names), 4, 4 * i + 4, projection="polar")
        plot.longitudinal_lobes(params, math.radians(30.0), ax=ax)
        ax.set_title("longitudinal lobes", fontsize=7)
        p = results[name]["params"]
        fig.text(
            0.01,
            1.0 - (i + 0.5) / len(names),
            f"eta {p['eta']:.3f}\nsigma_a\n{np.round(p['sigma_a'], 3)}\n"
            f"beta_m {p['beta_m']:.3f}\nbeta_n {p['beta_n']:.3f}\nalpha {p['alpha_deg']:.2f} deg",
            fontsize=6,
            va="center",
        )
    fig.tight_layout(rect=(0.07, 0.0, 1.0, 1.0))
    fig.savefig(FIGURE, dpi=80)
    plt.close(fig)
    print(f"wrote {FIGURE}")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--refit", action="store_true", help="fit again instead of reading " + FITS)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--depth", type=int, default=8, help="path length (Mitsuba's max_depth)")
    args = parser.parse_args(argv)
    if args.refit or not os.path.exists(FITS):
        results = fit_all()
    else:
        with open(FITS) as f:
            results = json.load(f)
    renders = {}
    for renderer in rc.RENDERERS:
        specs = [
            dict(
                renderer=renderer,
                setup="swatch",
                spp=args.spp,
                depth=args.depth,
                export=rc.export_text(results[name]["params"], renderer),
            )
            for name in results
        ]
        try:
            images = rc.render(specs, timeout=3000)
        except rc.RendererUnavailable as e:
            print(f"{renderer}: skipped ({e})")
            continue
        for name, (image, _) in zip(results, images):
            renders[(renderer, name)] = image
            print(f"{renderer} {name}: mean pixel {image.mean(axis=(0, 1))}")
    figure(results, renders)


if __name__ == "__main__":
    main()
