"""Render checks: one straight fiber rendered by Mitsuba 3 and Blender Cycles, against hairjax.

The renderer's input is what ``hairjax export`` writes (the CLI, run on a result file), used
the way a user would: Mitsuba's dictionary through ``mi.load_dict``, Blender's Python snippet
through ``exec`` in Blender. The scene (docs/rendering.md, "Render checks"):

- one straight fiber of radius ``RADIUS`` along the world x axis (hairjax's fiber frame is the
  world frame: x the tangent from the first control point to the last), a Mitsuba
  ``bsplinecurve`` or a Blender hair-curves object drawn as 3D curves;
- a distant light of irradiance ``IRRADIANCE`` arriving along -wi (Mitsuba ``directional``,
  Blender sun lamp of angle 0), nothing else in the scene, direct lighting only;
- an orthographic camera looking along -wo, its image columns across the fiber and its
  rows along it, a one-pixel box filter.

Near field: column c of the image sees offsets s in [s_c - p/2, s_c + p/2] across the fiber
(p the pixel width); the camera ray at offset s meets the fiber where h = -s / RADIUS
(docs/conventions.md: h = -q . (x x w) for the hit point q and the normalised projection w of
wo). The renderers return the cosine-weighted bracket times the light's irradiance, so the
expected column value is IRRADIANCE times the mean of ``bcsdf(wo, wi, h(s))`` over the pixel
(0 where |s| > RADIUS). Far field: a pixel of width p > 2 RADIUS centred on the fiber has the
value (2 RADIUS / p) IRRADIANCE ``bcsdf_far(wo, wi)``. Rows are independent estimates of the
same column value; their scatter gives the standard error.

Renders run in a child process (a renderer that aborts, e.g. Dr.Jit's llvm backend on an
LLVM it cannot compile with, cannot take the caller down): ``python render_check.py --child
SPEC.json OUT.npz`` renders the scenes described in SPEC.json. Blender runs in the Python
named by ``HAIRJAX_BLENDER_PYTHON`` (bpy 4.5 pins numpy < 2, which jax does not accept, so
it usually lives in an environment of its own), else in this one if it has bpy.

``python experiments/render_check.py`` runs every configuration for the renderers found,
prints the table and writes experiments/results/render_check.json and
docs/figures/render_check_<renderer>.png.
"""

from __future__ import annotations

import functools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

RADIUS = 0.5
IRRADIANCE = 2.0
RENDERERS = ("mitsuba", "cycles")
INSTALL = {
    "mitsuba": "`pip install mitsuba` (3.9.1 checked), and for its llvm_ad_rgb variant a libLLVM it can use "
    "(Debian: `apt-get install -y libllvm19`; or DRJIT_LIBLLVM_PATH=/path/to/libLLVM.so)",
    "cycles": '`python3.11 -m venv bpy-env && bpy-env/bin/pip install "bpy==4.5.*"` (bpy pins numpy < 2, '
    "jax needs numpy >= 2: keep it in its own environment) and HAIRJAX_BLENDER_PYTHON=bpy-env/bin/python",
}
HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

# Parameter sets, as fit results (tilt in degrees): blond to black, smooth to rough, tilt of
# both signs, eta away from 1.55. sigma_a from pbrt's melanin constants (hairjax.sigma_a_from_melanin).
_EU = np.array([0.419, 0.697, 1.37])
_PHEO = np.array([0.187, 0.4, 1.05])
PARAMS = {
    "brown": dict(eta=1.55, sigma_a=list(1.3 * _EU), beta_m=0.25, beta_n=0.3, alpha_deg=2.5),
    "blond": dict(eta=1.55, sigma_a=list(0.3 * _EU + 0.05 * _PHEO), beta_m=0.3, beta_n=0.3, alpha_deg=3.0),
    "black": dict(eta=1.55, sigma_a=list(8.0 * _EU), beta_m=0.25, beta_n=0.35, alpha_deg=2.0),
    "smooth": dict(eta=1.55, sigma_a=list(0.5 * _EU), beta_m=0.12, beta_n=0.18, alpha_deg=-3.0),
    "rough": dict(eta=1.55, sigma_a=list(0.8 * _EU), beta_m=0.7, beta_n=0.8, alpha_deg=0.0),
    "eta_low": dict(eta=1.33, sigma_a=list(0.4 * _EU + 0.6 * _PHEO), beta_m=0.3, beta_n=0.25, alpha_deg=-4.0),
    "eta_high": dict(eta=1.9, sigma_a=list(0.6 * _EU), beta_m=0.2, beta_n=0.3, alpha_deg=4.0),
}

# (theta_o, theta_i, phi) in degrees: wo toward the camera at azimuth 0, wi toward the light.
VIEWS = {
    "front": (20.0, -10.0, 25.0),
    "side": (30.0, -25.0, 80.0),
    "back": (10.0, 0.0, 175.0),
    "grazing_view": (72.0, -60.0, 140.0),
    "grazing_light": (-15.0, 70.0, 45.0),
}

# The configurations of the full check: every parameter set in every view.
CONFIGS = [(p, v) for p in PARAMS for v in VIEWS]


def directions(view):
    """(wo, wi) unit vectors in the world (= hairjax's fiber) frame for a VIEWS entry."""
    theta_o, theta_i, phi = (math.radians(x) for x in view)
    wo = np.array([math.sin(theta_o), math.cos(theta_o), 0.0])
    wi = np.array([math.sin(theta_i), math.cos(theta_i) * math.cos(phi), math.cos(theta_i) * math.sin(phi)])
    return wo, wi


def across(wo):
    """a = x cross w: the image direction across the fiber along which s is measured (h = -s / RADIUS)."""
    w = np.array([0.0, wo[1], wo[2]])
    w /= np.linalg.norm(w)
    return np.cross([1.0, 0.0, 0.0], w)


def export_text(params, renderer):
    """What ``hairjax export --to <renderer's format>`` writes for a result holding ``params``."""
    from hairjax.cli import main

    fmt = {"mitsuba": "mitsuba", "cycles": "blender"}[renderer]
    with tempfile.TemporaryDirectory() as tmp:
        result = os.path.join(tmp, "result.json")
        out = os.path.join(tmp, "out.txt")
        with open(result, "w") as f:
            json.dump({"params": dict(params, scale=1.0), "channels": ["r", "g", "b"]}, f)
        if main(["--quiet", "export", result, "--to", fmt, "--out", out]) != 0:
            raise RuntimeError(f"hairjax export --to {fmt} failed for {params}")
        with open(out) as f:
            return f.read()


def scene_spec(params, view, setup, *, renderer, spp, rows, seed=0, width=None):
    """A JSON-able scene for the child: directions, image size, pixel width, the export's text.

    setup "near": ``width`` columns (default 40) over 2.5 fiber diameters; "far": 5 columns of
    width 2.4 RADIUS, the fiber inside the middle one (Blender renders at least 4 columns).
    """
    wo, wi = directions(view)
    if setup == "near":
        width = width or 40
        pixel = 2.5 * 2.0 * RADIUS / width
    elif setup == "far":
        width, pixel = 5, 2.4 * RADIUS
    else:
        raise ValueError(f"setup must be 'near' or 'far', got {setup!r}")
    return dict(
        renderer=renderer,
        setup=setup,
        wo=wo.tolist(),
        wi=wi.tolist(),
        width=width,
        height=rows,
        pixel=pixel,
        spp=spp,
        seed=seed,
        radius=RADIUS,
        irradiance=IRRADIANCE,
        export=export_text(params, renderer),
    )


# --- the child: renders with the renderer itself ------------------------------------------------


def _camera_axes(wo):
    """(right, up, back): up = the fiber's image direction, back = wo (the camera looks along -wo)."""
    back = np.asarray(wo, float) / np.linalg.norm(wo)
    up = np.array([1.0, 0.0, 0.0]) - back * back[0]
    up /= np.linalg.norm(up)
    return np.cross(up, back), up, back


def _fiber_points(spec):
    """x of the control points: a fiber long enough that its ends stay far outside the image at
    any inclination, in segments of at most 20 radii (collinear, equally spaced points: straight)."""
    cos_o = math.sqrt(max(1.0 - spec["wo"][0] ** 2, 1e-4))
    length = 1.5 * spec["height"] * spec["pixel"] / cos_o + 40.0 * spec["radius"]
    count = max(6, int(math.ceil(length / (20.0 * spec["radius"]))) + 1)
    return np.linspace(-0.5 * length, 0.5 * length, count) * spec.get("direction", 1.0)


def _render_mitsuba(spec, tmp):
    import drjit as dr
    import mitsuba as mi

    mi.set_variant(spec.get("variant", "llvm_ad_rgb"))
    bsdf = json.loads(spec["export"])  # the dictionary `hairjax export --to mitsuba` wrote
    if spec.get("bsdf_type"):
        bsdf["type"] = spec["bsdf_type"]
        for key, value in spec.get("bsdf_extra", {}).items():
            bsdf[key] = value
    if spec.get("import"):
        __import__(spec["import"])
    xs = _fiber_points(spec)
    path = os.path.join(tmp, "fiber.txt")
    with open(path, "w") as f:  # a cubic B-spline through collinear, equally spaced control points
        f.writelines(f"{x:.9g} 0 0 {spec['radius']:.9g}\n" for x in xs)
    occluder = {}
    if spec.get("occluder"):  # a black fiber parallel to the first, between it and the light
        y, z = spec["occluder"]
        occluder_path = os.path.join(tmp, "occluder.txt")
        with open(occluder_path, "w") as f:
            f.writelines(f"{x:.9g} {y:.9g} {z:.9g} {spec['radius']:.9g}\n" for x in xs)
        black = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
        occluder = {"occluder": {"type": "bsplinecurve", "filename": occluder_path, "bsdf": black}}
    _, up, back = _camera_axes(spec["wo"])
    w, h, pixel = spec["width"], spec["height"], spec["pixel"]
    # The camera stands farther away than any point of the fiber (orthographic rays start there).
    distance = 2.0 * np.abs(xs).max() + 10.0
    to_world = mi.ScalarTransform4f.look_at(
        origin=(back * distance).tolist(), target=[0, 0, 0], up=up.tolist()
    )
    # Mitsuba's orthographic sensor spans [-1, 1] across the film's width: scale to w pixels.
    to_world = to_world @ mi.ScalarTransform4f.scale([0.5 * w * pixel, 0.5 * w * pixel, 1.0])
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
            "sensor": {
                "type": "orthographic",
                "to_world": to_world,
                "near_clip": 1.0,
                "far_clip": 4.0 * distance,
                "film": {
                    "type": "hdrfilm",
                    "width": w,
                    "height": h,
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                    "sample_border": False,
                },
                "sampler": {"type": spec.get("sampler", "stratified"), "sample_count": spec["spp"]},
            },
            "fiber": {"type": "bsplinecurve", "filename": path, "bsdf": bsdf},
            **occluder,
            "light": {
                "type": "directional",
                "direction": (-np.asarray(spec["wi"])).tolist(),
                "irradiance": {"type": "rgb", "value": spec["irradiance"]},
            },
        }
    )
    image = np.asarray(mi.render(scene, spp=spec["spp"], seed=spec["seed"]), dtype=np.float64)[..., :3]
    # Each column's offset along `across`, from the sensor's own rays through the column centres.
    sensor = scene.sensors()[0]
    xs = (np.arange(w) + 0.5) / w
    rays, _ = sensor.sample_ray(
        0.0, 0.5, mi.Point2f(xs.astype(np.float32), np.full(w, 0.5, np.float32)), mi.Point2f(0.5, 0.5)
    )
    origin = np.stack([np.asarray(c, dtype=np.float64) for c in (rays.o.x, rays.o.y, rays.o.z)], -1)
    dr.sync_thread()
    return image, origin @ across(spec["wo"])


def _render_cycles(spec, tmp):
    import bpy
    import mathutils

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.samples = spec["spp"]
    cy.use_adaptive_sampling = False
    cy.use_denoising = False
    cy.max_bounces = 0  # direct lighting only: the camera hit and its light sample
    cy.pixel_filter_type = "BOX"
    cy.filter_width = 1.0
    cy.seed = spec["seed"]
    # One Owen-scrambled Sobol sequence per pixel, seeded by the pixel: pixels are independent
    # estimates. The default blue-noise pattern correlates neighbouring pixels on purpose, which
    # the rows' scatter would not see. The pattern is listed with Cycles' debug options.
    bpy.context.preferences.experimental.use_cycles_debug = True
    bpy.context.preferences.view.show_developer_ui = True
    cy.sampling_pattern = "SOBOL_BURLEY"
    cy.blur_glossy = 0.0
    cy.sample_clamp_direct = 0.0
    scene.cycles_curves.shape = spec.get("curve_shape", "THICK")
    scene.render.threads_mode = "FIXED"
    scene.render.threads = spec.get("threads", 2)
    scene.render.resolution_x, scene.render.resolution_y = spec["width"], spec["height"]
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = False
    scene.view_settings.view_transform = "Standard"
    world = bpy.data.worlds.new("black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
    scene.world = world

    curves = bpy.data.hair_curves.new("fiber")
    xs = _fiber_points(spec)
    curves.add_curves([len(xs)])
    for k, x in enumerate(xs):
        curves.points[k].position = (float(x), 0.0, 0.0)
        curves.points[k].radius = spec["radius"]
    fiber = bpy.data.objects.new("fiber", curves)
    scene.collection.objects.link(fiber)
    fiber.visible_shadow = spec.get("casts_shadow", True)
    namespace = {}
    exec(spec["export"], namespace)  # the snippet `hairjax export --to blender` wrote; it leaves `mat`
    curves.materials.append(namespace["mat"])
    if spec.get("occluder"):  # a black fiber parallel to the first, between it and the light
        y, z = spec["occluder"]
        other = bpy.data.hair_curves.new("occluder")
        other.add_curves([len(xs)])
        for k, x in enumerate(xs):
            other.points[k].position = (float(x), y, z)
            other.points[k].radius = spec["radius"]
        black = bpy.data.materials.new("black")
        black.use_nodes = True
        black.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.0, 0.0, 0.0, 1.0)
        black.node_tree.nodes["Principled BSDF"].inputs["Specular IOR Level"].default_value = 0.0
        other.materials.append(black)
        scene.collection.objects.link(bpy.data.objects.new("occluder", other))

    def rotation(back, up):
        back = np.asarray(back, float) / np.linalg.norm(back)
        up = np.asarray(up, float) - back * np.dot(up, back)
        up /= np.linalg.norm(up)
        return mathutils.Matrix(np.stack([np.cross(up, back), up, back], 1).tolist()).to_4x4()

    sun = bpy.data.lights.new("sun", "SUN")
    sun.energy = spec["irradiance"]  # a sun lamp's strength is its irradiance, W / m^2
    sun.angle = 0.0
    sun_object = bpy.data.objects.new("sun", sun)
    scene.collection.objects.link(sun_object)
    wi = np.asarray(spec["wi"], float)
    sun_object.matrix_world = rotation(
        wi, [0.0, 0.0, 1.0] if abs(wi[2]) < 0.9 else [0.0, 1.0, 0.0]
    )  # emits along -wi

    right, up, back = _camera_axes(spec["wo"])
    camera = bpy.data.cameras.new("camera")
    camera.type = "ORTHO"
    camera.sensor_fit = "HORIZONTAL"
    camera.ortho_scale = spec["width"] * spec["pixel"]
    distance = 2.0 * np.abs(xs).max() + 10.0  # farther away than any point of the fiber
    camera.clip_end = 4.0 * distance
    camera_object = bpy.data.objects.new("camera", camera)
    scene.collection.objects.link(camera_object)
    m = rotation(back, up)
    m.translation = mathutils.Vector((back * distance).tolist())
    camera_object.matrix_world = m
    scene.camera = camera_object

    path = os.path.join(tmp, "render.exr")
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path)
    pixels = np.array(img.pixels[:], dtype=np.float64).reshape(img.size[1], img.size[0], 4)[::-1, :, :3]
    bpy.data.images.remove(img)
    # Column centres along the camera's x axis (its `right`), converted to offsets along `across`.
    centres = (np.arange(spec["width"]) + 0.5 - 0.5 * spec["width"]) * spec["pixel"]
    return pixels, centres * float(np.dot(right, across(spec["wo"])))


def _node_values(spec):
    """Blender: exec the snippet; the node's model, parametrisation and enabled inputs' values."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    namespace = {}
    exec(spec["export"], namespace)
    node = next(n for n in namespace["mat"].node_tree.nodes if n.bl_idname == "ShaderNodeBsdfHairPrincipled")
    inputs = {
        i.name: (list(i.default_value) if hasattr(i.default_value, "__len__") else i.default_value)
        for i in node.inputs
        if i.enabled and hasattr(i, "default_value")
    }
    linked = node.outputs["BSDF"].is_linked
    return dict(
        model=node.model,
        parametrization=node.parametrization,
        inputs=inputs,
        linked=linked,
        version=bpy.app.version_string,
    )


def _child(spec_path, out_path):
    with open(spec_path) as f:
        specs = json.load(f)
    if specs[0].get("setup") == "node":
        with open(out_path, "w") as f:
            json.dump(_node_values(specs[0]), f)
        return
    images, offsets = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in specs:
            if spec.get("setup") == "swatch":  # experiments/render_swatch.py's scenes
                import render_swatch

                image, s = render_swatch.render_scene(spec, tmp), np.zeros(0)
            else:
                render = _render_mitsuba if spec["renderer"] == "mitsuba" else _render_cycles
                image, s = render(spec, tmp)
            images.append(image)
            offsets.append(s)
    with open(out_path, "wb") as f:
        np.savez(
            f, **{f"image{k}": a for k, a in enumerate(images)}, **{f"s{k}": a for k, a in enumerate(offsets)}
        )


# --- the parent: runs the child, predicts, compares ---------------------------------------------


class RendererUnavailable(RuntimeError):
    """The renderer is not installed here (the message says how to install it)."""


def blender_python():
    """The Python that has bpy: HAIRJAX_BLENDER_PYTHON, else this one if it imports bpy; or raise."""
    exe = os.environ.get("HAIRJAX_BLENDER_PYTHON")
    candidates = [exe] if exe else [sys.executable]
    for exe in candidates:
        try:
            run = subprocess.run(
                [exe, "-c", "import bpy, sys; print(bpy.app.version_string)"],
                capture_output=True,
                text=True,
                timeout=180,
            )
        except (OSError, subprocess.TimeoutExpired) as e:
            raise RendererUnavailable(
                f"{exe} cannot import bpy ({e}); install: {INSTALL['cycles']}"
            ) from None
        if run.returncode == 0 and run.stdout.strip():
            return exe
    raise RendererUnavailable(f"no Python with bpy (tried {candidates}); install: {INSTALL['cycles']}")


def mitsuba_python():
    """This Python, if it imports mitsuba with the llvm_ad_rgb variant; or raise."""
    run = subprocess.run(
        [sys.executable, "-c", "import mitsuba as mi; mi.set_variant('llvm_ad_rgb')"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or ["no output"])[-1]
        raise RendererUnavailable(
            f"mitsuba llvm_ad_rgb is not usable here ({last}); install: {INSTALL['mitsuba']}"
        )
    return sys.executable


def _run_child(specs, *, timeout, env):
    renderer = specs[0]["renderer"]
    exe = mitsuba_python() if renderer == "mitsuba" else blender_python()
    tmp = tempfile.mkdtemp(prefix="hairjax-render-")
    spec_path, out_path = os.path.join(tmp, "spec.json"), os.path.join(tmp, "out")
    with open(spec_path, "w") as f:
        json.dump(specs, f)
    env = dict(os.environ, **(env or {}))
    env["PYTHONPATH"] = os.pathsep.join([REPO, HERE, os.environ.get("PYTHONPATH", "")])
    try:
        run = subprocess.run(
            [exe, os.path.abspath(__file__), "--child", spec_path, out_path],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=env,
        )
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"{renderer} did not finish {len(specs)} scenes in {timeout} s") from None
    if run.returncode != 0 or not os.path.exists(out_path):
        lines = [ln for ln in (run.stderr + run.stdout).splitlines() if ln.strip()]
        raise RuntimeError(f"{renderer} render child exited with {run.returncode}:\n" + "\n".join(lines[-6:]))
    return tmp, out_path


def render(specs, *, timeout=900, env=None):
    """Render the scenes in a child process; [(image (H, W, 3), column offsets s (W,))] per spec.

    All specs name the same renderer. ``env``: extra environment variables for the child.
    Raises RendererUnavailable if the renderer is missing, RuntimeError (with the child's last
    lines of output) if the child fails or aborts.
    """
    tmp, out_path = _run_child(specs, timeout=timeout, env=env)
    try:
        data = np.load(out_path)
        return [(data[f"image{k}"], data[f"s{k}"]) for k in range(len(specs))]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def blender_node(export, *, timeout=300):
    """The node that Blender builds from the exported snippet: model, parametrisation, enabled inputs."""
    tmp, out_path = _run_child(
        [dict(renderer="cycles", setup="node", export=export)], timeout=timeout, env=None
    )
    try:
        with open(out_path) as f:
            return json.load(f)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _section(aspect):
    """hairjax's cross-section for a render: the circle (None), or an elliptical fiber of random
    orientation with the curve radius as its semi-major axis (the plugin's ``aspect``)."""
    import hairjax

    return hairjax.Circle() if aspect is None else hairjax.Ellipse(1.0, aspect, None)


@functools.lru_cache(maxsize=None)
def model_function(renderer, *, bessel, aspect=None):
    """f(params, wo, wi, h) -> (..., 3): the hairjax model to compare a renderer with.

    bessel "compat": hairjax with the renderer's own I0 approximation (Mitsuba 3's 11-term
    series, ``longitudinal="mitsuba"``; Cycles' is pbrt's 10-term one, ``"pbrt"``);
    "exact": hairjax's own model (``longitudinal="exact"``). ``aspect``: :func:`_section`.
    """
    import jax

    import hairjax

    longitudinal = "exact" if bessel == "exact" else {"mitsuba": "mitsuba", "cycles": "pbrt"}[renderer]
    section = _section(aspect)
    return jax.jit(
        lambda p, wo, wi, h: hairjax.bcsdf(p, wo, wi, h, longitudinal=longitudinal, cross_section=section)
    )


def hair_params(params):
    import hairjax

    return hairjax.HairParams.from_degrees(
        **{k: (tuple(v) if k == "sigma_a" else v) for k, v in params.items()}
    )


def center_weight(spec):
    """The weight of the pixel centre in the renderer's pixel estimate: 1/spp in Cycles, else 0.

    Cycles puts the first sample of every pixel at its centre (``rand_filter = (0.5, 0.5)`` for
    sample 0 in integrator/init_from_camera.h) and spreads the others over the pixel, so its
    pixel is (1 - 1/N) x the pixel mean + (1/N) x the value at the centre, N samples per pixel.
    """
    return 1.0 / spec["spp"] if spec["renderer"] == "cycles" else 0.0


def _model_at(spec, params, model, h):
    wo = np.broadcast_to(np.asarray(spec["wo"]), h.shape + (3,))
    wi = np.broadcast_to(np.asarray(spec["wi"]), h.shape + (3,))
    return np.asarray(model(hair_params(params), wo, wi, np.clip(h, -1.0, 1.0)), dtype=np.float64)


def predict(spec, params, offsets, model, *, order=24):
    """Expected pixel values (W, 3): IRRADIANCE x the mean of model(h(s)) over each pixel's offsets.

    The pixel's offsets [s_c - p/2, s_c + p/2] cover h in [h_0, h_1] (clipped to [-1, 1]); the
    mean is (RADIUS / p) int S dh, by Gauss-Legendre in gamma = asin h (dh = cos gamma dgamma),
    which removes the square-root behaviour of S at the fiber's edges. Cycles' centre sample
    is added with its weight (:func:`center_weight`).
    """
    pixel, radius = spec["pixel"], spec["radius"]
    h_a = np.clip(-(offsets + 0.5 * pixel) / radius, -1.0, 1.0)
    h_b = np.clip(-(offsets - 0.5 * pixel) / radius, -1.0, 1.0)
    g_a, g_b = np.arcsin(h_a), np.arcsin(h_b)
    x, w = np.polynomial.legendre.leggauss(order)
    gamma = 0.5 * (g_a + g_b)[:, None] + 0.5 * (g_b - g_a)[:, None] * x[None, :]
    weight = 0.5 * (g_b - g_a)[:, None] * w[None, :] * np.cos(gamma)
    mean = (radius / pixel) * np.einsum("wkc,wk->wc", _model_at(spec, params, model, np.sin(gamma)), weight)
    h_c = -offsets / radius
    centre = _model_at(spec, params, model, h_c) * (np.abs(h_c) < 1.0)[:, None]
    c = center_weight(spec)
    return spec["irradiance"] * ((1.0 - c) * mean + c * centre)


# The agreement criterion (docs/rendering.md): a column's mean over the rows differs from the
# expected value by less than Z_LIMIT standard errors plus a float32 floor (both renderers
# evaluate the model in float32: Mitsuba's hair eval agrees with hairjax to 4.4e-4 for 99.9 %
# of directions, docs/models.md "Agreement with the peers"); the width-integrated value and
# the far-field pixel by less than Z_TOTAL standard errors plus the floor, and by less than
# REL_LIMIT relative.
Z_LIMIT, Z_TOTAL, FLOOR, REL_LIMIT = 4.0, 3.0, 5e-4, 0.01


def compare(image, expected, *, rel_limit=REL_LIMIT):
    """A render (H, W, 3) against its expected column values (W, 3): statistics and verdict.

    Rows are independent estimates of their column's value; se is the standard error of the
    column mean from their scatter. Columns whose expected value is below 1e-3 of the
    largest are left out of the per-column test (the empty background must be 0 there).
    Returns a dict: ``ok``, ``max_abs_z`` (over kept columns, in units of se), ``max_rel``,
    ``total_rel`` and ``total_z`` (the sum over columns: the width-integrated value),
    ``background``, and the column means, errors and expectations.
    """
    mean = image.mean(axis=0)
    se = image.std(axis=0, ddof=1) / math.sqrt(image.shape[0])
    e_max = float(expected.max())
    keep = expected > 1e-3 * e_max
    allowed = Z_LIMIT * se + FLOOR * expected + 0.02 * FLOOR * e_max
    z = np.where(keep, (mean - expected) / np.maximum(se, 1e-30), 0.0)
    rel = np.where(keep, np.abs(mean - expected) / np.where(keep, expected, 1.0), 0.0)
    total, total_expected = mean.sum(axis=0), expected.sum(axis=0)
    total_se = np.sqrt((se**2).sum(axis=0))
    total_ok = (np.abs(total - total_expected) < Z_TOTAL * total_se + FLOOR * total_expected) & (
        np.abs(total / total_expected - 1.0) < rel_limit
    )
    empty = expected.max(axis=1) == 0.0
    background = float(np.abs(mean[empty]).max()) if empty.any() else 0.0
    columns_ok = bool(np.all(np.abs(mean - expected)[keep] < allowed[keep]))
    return dict(
        ok=bool(columns_ok and total_ok.all() and background <= FLOOR * e_max),
        max_abs_z=float(np.abs(z).max()),
        max_rel=float(rel.max()),
        kept=int(keep.sum()),
        total_rel=(total / total_expected - 1.0).tolist(),
        total_z=((total - total_expected) / total_se).tolist(),
        background=background,
        mean=mean.tolist(),
        se=se.tolist(),
        expected=expected.tolist(),
    )


def compare_far(image, expected, *, rel_limit=REL_LIMIT):
    """The far-field render (H, 5 columns, 3): its middle column against the expected pixel (3,)."""
    column = image[:, image.shape[1] // 2, :]
    mean = column.mean(axis=0)
    se = column.std(axis=0, ddof=1) / math.sqrt(column.shape[0])
    rel = mean / expected - 1.0
    ok = (np.abs(mean - expected) < Z_TOTAL * se + FLOOR * expected) & (np.abs(rel) < rel_limit)
    outside = float(np.abs(np.delete(image, image.shape[1] // 2, axis=1)).max())
    return dict(
        ok=bool(ok.all() and outside == 0.0),
        rel=rel.tolist(),
        z=((mean - expected) / se).tolist(),
        mean=mean.tolist(),
        se=se.tolist(),
        expected=expected.tolist(),
        outside=outside,
    )


@functools.lru_cache(maxsize=None)
def far_model_function(renderer, *, bessel, aspect=None):
    """f(params, wo, wi) -> (3,): ``hairjax.bcsdf_far``, the longitudinal lobe and section of
    :func:`model_function`."""
    import jax

    import hairjax

    longitudinal = "exact" if bessel == "exact" else {"mitsuba": "mitsuba", "cycles": "pbrt"}[renderer]
    section = _section(aspect)
    return jax.jit(
        lambda p, wo, wi: hairjax.bcsdf_far(
            p, wo, wi, longitudinal=longitudinal, azimuthal="reference", cross_section=section
        )
    )


def far_value(spec, params, model_far, model):
    """Expected far-field pixel (3,): (2 RADIUS / p) IRRADIANCE bcsdf_far(wo, wi) + Cycles' centre sample."""
    far = np.asarray(
        model_far(hair_params(params), np.asarray(spec["wo"]), np.asarray(spec["wi"])), np.float64
    )
    c = center_weight(spec)
    centre = _model_at(spec, params, model, np.zeros(1))[0]  # the pixel's centre is the fiber's axis
    return spec["irradiance"] * ((1.0 - c) * (2.0 * spec["radius"] / spec["pixel"]) * far + c * centre)


def check(
    renderer,
    configs,
    *,
    spp=64,
    rows=40,
    far_spp=64,
    far_rows=64,
    seed=0,
    extra=None,
    rel_limit=REL_LIMIT,
    also=(),
    exact=True,
    aspect=None,
):
    """Render every (parameter set, view) near and far, and compare with hairjax.

    Returns one record per configuration: its names, the near-field statistics against the
    compat model (``near``) and against hairjax's exact lobe (``near_exact``), and the same for
    the far field (``far``, ``far_exact``). ``extra``: spec entries added to every scene;
    ``rel_limit``: the relative bound on width-integrated and far-field values (a run with
    few samples cannot resolve 1 %); ``also``: more specs rendered by the same child process,
    whose (image, offsets) are returned after the records: ``(records, also_images)``;
    ``exact``: also compare with hairjax's exact lobe; ``aspect``: the prediction is of an
    elliptical fiber of random orientation with that minor / major ratio (:func:`_section`),
    what the hairjax plugin renders with ``cross_section="random"``.
    """
    specs = []
    for pset, view in configs:
        for setup, n_spp, n_rows in (("near", spp, rows), ("far", far_spp, far_rows)):
            spec = scene_spec(
                PARAMS[pset], VIEWS[view], setup, renderer=renderer, spp=n_spp, rows=n_rows, seed=seed
            )
            spec.update(extra or {})
            specs.append(spec)
    images = render(specs + list(also))
    models = ("compat", "exact") if exact else ("compat",)
    near = {b: model_function(renderer, bessel=b, aspect=aspect) for b in models}
    far = {b: far_model_function(renderer, bessel=b, aspect=aspect) for b in models}
    records = []
    for k, (pset, view) in enumerate(configs):
        (near_image, offsets), (far_image, _) = images[2 * k], images[2 * k + 1]
        near_spec, far_spec = specs[2 * k], specs[2 * k + 1]
        record = dict(renderer=renderer, params=pset, view=view, spec={"near": near_spec, "far": far_spec})
        for b, suffix in (("compat", ""), ("exact", "_exact"))[: len(models)]:
            expected = predict(near_spec, PARAMS[pset], offsets, near[b])
            record["near" + suffix] = compare(near_image, expected, rel_limit=rel_limit)
            expected = far_value(far_spec, PARAMS[pset], far[b], near[b])
            record["far" + suffix] = compare_far(far_image, expected, rel_limit=rel_limit)
        record["offsets"] = offsets.tolist()
        records.append(record)
    return (records, images[len(specs) :]) if also else records


# --- the full check: python experiments/render_check.py ------------------------------------------


def shadow_study(renderer, *, spp, rows, extra=None):
    """Does the curve shadow its own transmission? A back-lit fiber (TT through it) three ways.

    "alone": as in the checks; "occluded": a second, black fiber 3 radii toward the light
    (its shadow covers the first: shadow rays are traced and other curves block them);
    Cycles also "no_shadow" (the fiber invisible to shadow rays). Returns the width-integrated
    render / model ratio (green channel) per case.
    """
    pset, view = "blond", "back"
    spec = scene_spec(PARAMS[pset], VIEWS[view], "near", renderer=renderer, spp=spp, rows=rows)
    spec.update(extra or {})
    wi = np.asarray(spec["wi"])
    toward = np.array([0.0, wi[1], wi[2]]) / math.hypot(wi[1], wi[2])
    cases = {"alone": spec, "occluded": dict(spec, occluder=(3.0 * RADIUS * toward[1:]).tolist())}
    if renderer == "cycles":
        cases["no_shadow"] = dict(spec, casts_shadow=False)
    images = render(list(cases.values()))
    model = model_function(renderer, bessel="compat")
    out = {}
    for name, (image, offsets) in zip(cases, images):
        expected = predict(spec, PARAMS[pset], offsets, model)
        out[name] = float(image.mean(axis=0)[:, 1].sum() / expected[:, 1].sum())
    return out


def seed_study(renderer, configs, *, spp, rows, extra=None):
    """The standard errors from the rows' scatter against two independent renders (seeds 0, 1).

    Returns the standard deviation of (mean_0 - mean_1) / sqrt(se_0^2 + se_1^2) over the kept
    columns and channels: 1 when the rows' scatter is the render's noise.
    """
    specs = []
    for pset, view in configs:
        for seed in (0, 1):
            spec = scene_spec(
                PARAMS[pset], VIEWS[view], "near", renderer=renderer, spp=spp, rows=rows, seed=seed
            )
            spec.update(extra or {})
            specs.append(spec)
    images = render(specs)
    z = []
    for k in range(len(configs)):
        a, b = images[2 * k][0], images[2 * k + 1][0]
        m = [x.mean(axis=0) for x in (a, b)]
        se = [x.std(axis=0, ddof=1) / math.sqrt(x.shape[0]) for x in (a, b)]
        keep = (m[0] > 1e-3 * m[0].max()) & (se[0] + se[1] > 0)
        z.append(((m[0] - m[1]) / np.sqrt(se[0] ** 2 + se[1] ** 2 + 1e-300))[keep])
    return float(np.std(np.concatenate(z))), int(sum(len(x) for x in z))


RUNS = {  # (renderer, label): check() keywords
    ("mitsuba", "bsplinecurve"): dict(spp=256, rows=40, far_spp=4096, far_rows=256),
    ("cycles", "3D curves"): dict(spp=64, rows=40, far_spp=256, far_rows=256, extra={"curve_shape": "THICK"}),
    ("cycles", "ribbons"): dict(spp=64, rows=40, far_spp=256, far_rows=256, extra={"curve_shape": "RIBBONS"}),
}


def _summary(record):
    n, f, ne, fe = record["near"], record["far"], record["near_exact"], record["far_exact"]
    return dict(
        params=record["params"],
        view=record["view"],
        ok=bool(n["ok"] and f["ok"]),
        near_ok=n["ok"],
        far_ok=f["ok"],
        near_max_abs_z=n["max_abs_z"],
        near_max_rel=n["max_rel"],
        near_total_rel=n["total_rel"],
        near_total_z=n["total_z"],
        far_rel=f["rel"],
        far_z=f["z"],
        exact_near_total_rel=ne["total_rel"],
        exact_far_rel=fe["rel"],
    )


def figure(path, records, title):
    """Near-field profiles (green channel) and their relative differences, one panel per configuration.

    Left axis: render columns (points) and hairjax with the renderer's I0 (line). Right axis, in
    percent of the model: render - model with 2 standard errors (grey), and hairjax's exact lobe
    - the renderer's I0 (orange): the renderer's approximation.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params, views = list(PARAMS), list(VIEWS)
    fig, axes = plt.subplots(
        len(params), len(views), figsize=(2.9 * len(views), 1.9 * len(params)), squeeze=False
    )
    by_name = {(r["params"], r["view"]): r for r in records}
    for i, pset in enumerate(params):
        for j, view in enumerate(views):
            ax = axes[i, j]
            r = by_name.get((pset, view))
            if r is None:
                ax.axis("off")
                continue
            h = -np.asarray(r["offsets"]) / RADIUS
            n = r["near"]
            mean, se, expected = (np.asarray(n[k])[:, 1] for k in ("mean", "se", "expected"))
            exact = np.asarray(r["near_exact"]["expected"])[:, 1]
            keep = expected > 1e-2 * expected.max()
            inside = np.abs(h) < 1.0
            ax.plot(h[inside], mean[inside], ".", ms=3, color="k")
            ax.plot(h[inside], expected[inside], "-", color="tab:green", lw=1)
            ax.tick_params(labelsize=5)
            res = ax.twinx()
            res.errorbar(
                h[keep],
                100 * (mean[keep] / expected[keep] - 1),
                yerr=200 * se[keep] / expected[keep],
                fmt="none",
                ecolor="0.6",
                lw=0.8,
            )
            res.plot(h[keep], 100 * (exact[keep] / expected[keep] - 1), "--", color="tab:orange", lw=0.8)
            res.axhline(0.0, color="0.8", lw=0.5)
            res.set_ylim(-3, 3)
            res.tick_params(labelsize=5, colors="0.4")
            mark = "" if (n["ok"] and r["far"]["ok"]) else " [missed]"
            ax.set_title(f"{pset} / {view}{mark}", fontsize=6)
            if i == len(params) - 1:
                ax.set_xlabel("h", fontsize=6)
    fig.suptitle(
        title + ": render (points), hairjax with the renderer's I0 (green); right axis: "
        "render - model in % with 2 s.e. (grey), exact I0 - renderer's I0 in % (orange)",
        fontsize=7,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--renderers", default="mitsuba,cycles")
    parser.add_argument("--json", default=os.path.join(HERE, "results", "render_check.json"))
    parser.add_argument("--figures", default=os.path.join(REPO, "docs", "figures"))
    args = parser.parse_args(argv)
    wanted = args.renderers.split(",")
    results = {
        "criterion": dict(z_limit=Z_LIMIT, z_total=Z_TOTAL, floor=FLOOR, rel_limit=REL_LIMIT),
        "runs": [],
    }
    for (renderer, label), kwargs in RUNS.items():
        if renderer not in wanted:
            continue
        try:
            records = check(renderer, CONFIGS, **kwargs)
        except RendererUnavailable as e:
            print(f"{renderer}: skipped ({e})")
            continue
        extra = kwargs.get("extra")
        run = dict(
            renderer=renderer,
            label=label,
            settings={k: v for k, v in kwargs.items() if k != "extra"},
            extra=extra,
            configs=[_summary(r) for r in records],
            shadow=shadow_study(renderer, spp=kwargs["spp"], rows=kwargs["rows"], extra=extra),
            seed_z_std=seed_study(
                renderer, CONFIGS[::5], spp=kwargs["spp"], rows=kwargs["rows"], extra=extra
            ),
        )
        results["runs"].append(run)
        print(
            f"\n{renderer} ({label}): {sum(c['ok'] for c in run['configs'])} of {len(records)} "
            f"configurations meet the criterion; shadow study {run['shadow']}; "
            f"seed-to-seed z std {run['seed_z_std']}"
        )
        print(
            f"{'params':9s} {'view':14s} near max|z| max rel  width-int.  far rel (z)     "
            "| exact I0: near, far"
        )
        for c in run["configs"]:
            print(
                f"{c['params']:9s} {c['view']:14s} {c['near_max_abs_z']:5.1f} {c['near_max_rel']:8.4f} "
                f"{np.abs(c['near_total_rel']).max():9.5f}  {np.abs(c['far_rel']).max():8.5f} "
                f"({np.abs(c['far_z']).max():4.1f})  | {np.abs(c['exact_near_total_rel']).max():.4f}, "
                f"{np.abs(c['exact_far_rel']).max():.4f}{'' if c['ok'] else '   MISSED'}"
            )
        name = f"render_check_{renderer}" + ("" if renderer == "mitsuba" else "_" + label.split()[0].lower())
        figure(
            os.path.join(args.figures, name + ".png"),
            records,
            f"{renderer} ({label}) near field, green channel",
        )
    os.makedirs(os.path.dirname(args.json), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(results, f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--child":
    _child(sys.argv[2], sys.argv[3])
elif __name__ == "__main__":
    main()
