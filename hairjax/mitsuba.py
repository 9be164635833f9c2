"""hairjax's fiber model as a Mitsuba 3 BSDF: ``{"type": "hairjax", ...}``.

Usage (docs/rendering.md, section 4)::

    import mitsuba as mi
    mi.set_variant("llvm_ad_rgb")
    import hairjax.mitsuba          # registers "hairjax" and calls enable()
    bsdf = json.load(open("hair.json")) | {"type": "hairjax"}   # what `hairjax export --to mitsuba` wrote

The plugin takes Mitsuba ``hair``'s parameters (``int_ior``, ``ext_ior``, ``sigma_a`` or
``eumelanin`` / ``pheomelanin``, ``longitudinal_roughness``, ``azimuthal_roughness``,
``scale_tilt`` in degrees) and hairjax's options: ``bessel`` ("exact", the default, or
"mitsuba" / "pbrt" for the renderers' I0 approximations), ``cross_section`` ("circle", the
default, or "random": an elliptical fiber of random orientation, :class:`hairjax.Ellipse` with
``rotation=None``) and ``aspect`` (its minor / major axis ratio in (0, 1], default 0.85; the curve
radius is the semi-major axis, Cycles' convention, so sigma_a stays per curve radius). A fixed
orientation is not offered: Mitsuba's shading frame turns with the hit point around the curve,
so it gives the BSDF no direction fixed in the fiber to orient an ellipse by. ``eval``, ``pdf``, ``eval_pdf`` and
``sample`` evaluate :func:`hairjax.bcsdf`, :func:`hairjax.pdf` and :func:`hairjax.sample` on
Mitsuba's wavefronts through ``drjit.wrap`` (Dr.Jit arrays to JAX and back; derivatives flow
both ways in the ``*_ad_*`` variants). Sampling is hairjax's importance sampling: its four
uniforms are Mitsuba's ``sample1`` (split into two by pbrt's bit demultiplexing,
:func:`hairjax.compat.demux_float`) and ``sample2``.

Frames (docs/rendering.md, section 2): Mitsuba's shading frame has the fiber's tangent in y and
the normal in z; hairjax's has the tangent in x. Swapping x and y maps Mitsuba's angles onto
hairjax's (both take phi = atan2(w.z, w.<other axis>)); ``si.wi`` (toward the camera) is
hairjax's ``wo`` and Mitsuba's ``wo`` (toward the light) hairjax's ``wi``;
h = -si.wi.x / sqrt(si.wi.x^2 + si.wi.z^2), Mitsuba's own h.

A Python BSDF's methods must see arrays with values, so Dr.Jit's symbolic loops and calls
are switched off (:func:`enable`, called on import): the integrator then runs wavefront by
wavefront.
"""

from __future__ import annotations

import functools
import math

import drjit as dr
import jax
import jax.numpy as jnp
import mitsuba as mi
import numpy as np

from . import compat
from ._bcsdf import bcsdf
from ._color import sigma_a_from_melanin
from ._compile import use_persistent_cache
from ._cross_section import Circle, Ellipse
from ._params import HairParams
from ._sampling import pdf as _pdf
from ._sampling import sample as _sample
from ._validate import deferred

if mi.variant() is None:
    raise ImportError(
        "hairjax.mitsuba needs a Mitsuba variant: call mitsuba.set_variant('llvm_ad_rgb') (or another *_rgb "
        "variant) before importing it"
    )

BESSEL = ("exact", "mitsuba", "pbrt")
CROSS_SECTIONS = ("circle", "random")
FLAGS = (
    mi.BSDFFlags.GlossyReflection
    | mi.BSDFFlags.GlossyTransmission
    | mi.BSDFFlags.FrontSide
    | mi.BSDFFlags.BackSide
    | mi.BSDFFlags.NonSymmetric
)
_EXT_IOR_AIR = 1.000277  # Mitsuba's default ext_ior


def enable(*, cache=True):
    """Switch off Dr.Jit's symbolic loops and calls, so that the plugin's methods see values.

    ``cache``: if JAX has no persistent compilation cache yet, use hairjax's
    (:func:`hairjax._compile.use_persistent_cache`, as ``import hairjax`` already does), so that
    the plugin's programs (one per wavefront size bucket, seconds each) compile once per machine.
    """
    dr.set_flag(dr.JitFlag.SymbolicLoops, False)
    dr.set_flag(dr.JitFlag.SymbolicCalls, False)
    if cache:
        use_persistent_cache()


def _to_hairjax(x, y, z):
    """Mitsuba's shading frame (y = tangent) -> hairjax's (x = tangent), unit length, safe where 0."""
    w = jnp.stack([y, x, z], -1)
    norm = jnp.sqrt(jnp.sum(w * w, -1, keepdims=True))
    ok = norm > 0
    unit = jnp.where(ok, w / jnp.where(ok, norm, 1.0), jnp.asarray([0.0, 0.0, 1.0], w.dtype))
    return unit


def _offset(wo):
    """h from the camera direction (hairjax frame): -y / sqrt(y^2 + z^2), 0 along the fiber."""
    proj = jnp.sqrt(wo[..., 1] ** 2 + wo[..., 2] ** 2)
    ok = proj > 0
    return jnp.clip(jnp.where(ok, -wo[..., 1] / jnp.where(ok, proj, 1.0), 0.0), -1.0, 1.0)


def _params(melanin, eta, sigma_a, beta_m, beta_n, alpha_deg):
    """HairParams from the wrapped arguments: widths-1 arrays; sigma_a (3, 1), or (2, 1) melanin."""
    if melanin:
        sigma_a = sigma_a_from_melanin(sigma_a[0, 0], sigma_a[1, 0])
    else:
        sigma_a = sigma_a[:, 0]
    return HairParams(
        eta=eta[0],
        sigma_a=sigma_a,
        beta_m=beta_m[0],
        beta_n=beta_n[0],
        alpha=alpha_deg[0] * (math.pi / 180.0),
    )


MIN_BUCKET = 1024


def _bucket(n):
    """The padded wavefront length: the next power of two (at least MIN_BUCKET).

    Mitsuba's evaluated loops shrink the wavefront at every bounce to a size that changes from
    render to render; padding to a few sizes keeps JAX from compiling a program for each.
    """
    return max(MIN_BUCKET, 1 << max(int(n) - 1, 0).bit_length())


def _pad(x, m):
    """A Dr.Jit wavefront array (or vector of them) repeated at its last lane up to length m."""
    n = dr.width(x)
    index = dr.minimum(dr.arange(mi.UInt32, m), n - 1)
    return dr.gather(type(x), x, index)


def _cut(x, n):
    """The first n lanes of a wrapped function's output (a tensor's flat array)."""
    x = mi.Float(x.array) if hasattr(x, "array") else x
    return dr.gather(mi.Float, x, dr.arange(mi.UInt32, n))


def _section(random, aspect):
    """The cross-section of the wrapped functions: the circle, or Ellipse(1, aspect, None)."""
    return Ellipse(1.0, aspect[0], None) if random else Circle()


@functools.lru_cache(maxsize=None)
def _kernels(bessel, melanin, random):
    """The wrapped JAX functions for one I0 choice and pigment parametrisation: eval + pdf, sample.

    Each returns, last, a width-1 flag that is 1 where hairjax's checks failed (the checks are
    deferred out of the program, :func:`hairjax._validate.deferred`, so that JAX's persistent
    cache can keep the program; directions and h are made valid here, so only the parameters
    can fail).
    """

    def eval_pdf(wi, wo, eta, sigma_a, beta_m, beta_n, alpha_deg, aspect):
        params = _params(melanin, eta, sigma_a, beta_m, beta_n, alpha_deg)
        section = _section(random, aspect)
        v, l_ = _to_hairjax(*wi), _to_hairjax(*wo)
        h = _offset(v)
        value = bcsdf(params, v, l_, h, longitudinal=bessel, cross_section=section)
        density = _pdf(params, v, l_, h, cross_section=section)
        return value[:, 0], value[:, 1], value[:, 2], density

    def sample(wi, sample1, sample2, eta, sigma_a, beta_m, beta_n, alpha_deg, aspect):
        params = _params(melanin, eta, sigma_a, beta_m, beta_n, alpha_deg)
        v = _to_hairjax(*wi)
        h = _offset(v)
        u_lobe, u_azimuth = compat.demux_float(sample1)
        u = jnp.stack([u_lobe, sample2[0], sample2[1], u_azimuth], -1)
        u = jnp.clip(u, 0.0, 1.0 - jnp.finfo(u.dtype).epsneg)
        l_, density, weight = _sample(
            params, v, h, u, longitudinal=bessel, cross_section=_section(random, aspect)
        )
        # Back to Mitsuba's frame: swap x and y again.
        return l_[:, 1], l_[:, 0], l_[:, 2], density, weight[:, 0], weight[:, 1], weight[:, 2]

    def flagged(fn):
        # No compiler_options: drjit.wrap's reverse mode calls this inside a jit of its own.
        @jax.jit
        def run(*args):
            out, failed = deferred(fn)(*args)
            return (*out, failed.astype(jnp.float32)[None])

        return dr.wrap(source="drjit", target="jax")(run)

    return flagged(eval_pdf), flagged(sample)


def _raise_if_failed(flag, bsdf):
    if float(np.asarray(_cut(flag, 1))[0]) > 0:
        raise ValueError(
            f"{bsdf}: invalid parameters (eta >= 1, sigma_a >= 0, eumelanin and pheomelanin >= 0, "
            "longitudinal_roughness and azimuthal_roughness in (0, 1])"
        )


class HairjaxBSDF(mi.BSDF):
    """hairjax's near-field BCSDF (:func:`hairjax.bcsdf`) as a Mitsuba BSDF (module doc)."""

    def __init__(self, props):
        super().__init__(props)
        self.bessel = props.get("bessel", "exact")
        if self.bessel not in BESSEL:
            raise ValueError(f"hairjax BSDF: bessel must be one of {BESSEL}, got {self.bessel!r}")
        self.cross_section = props.get("cross_section", "circle")
        if self.cross_section not in CROSS_SECTIONS:
            raise ValueError(
                f"hairjax BSDF: cross_section must be one of {CROSS_SECTIONS}, got {self.cross_section!r}"
            )
        aspect = float(props.get("aspect", 0.85))
        if not (math.isfinite(aspect) and 0.0 < aspect <= 1.0):
            raise ValueError(f"hairjax BSDF: aspect must be finite and in (0, 1], got {aspect!r}")
        self.aspect = mi.Float(aspect)
        int_ior, ext_ior = float(props.get("int_ior", 1.55)), float(props.get("ext_ior", _EXT_IOR_AIR))
        self.eta = mi.Float(int_ior / ext_ior)
        if props.has_property("sigma_a"):
            value = props.get("sigma_a")
            sigma = [float(value)] * 3 if isinstance(value, (int, float)) else [float(c) for c in value]
            self.eumelanin = self.pheomelanin = None
            self.sigma_a = mi.Color3f(*sigma)
        else:
            self.eumelanin = mi.Float(float(props.get("eumelanin", 1.3)))
            self.pheomelanin = mi.Float(float(props.get("pheomelanin", 0.2)))
            self.sigma_a = None
        self.beta_m = mi.Float(float(props.get("longitudinal_roughness", 0.3)))
        self.beta_n = mi.Float(float(props.get("azimuthal_roughness", 0.3)))
        self.alpha_deg = mi.Float(float(props.get("scale_tilt", 2.0)))
        self.m_flags = FLAGS
        self.m_components = [FLAGS]

    def _args(self):
        """(kernels, the wrapped functions' parameter arguments)."""
        melanin = self.sigma_a is None
        pigment = mi.Color3f(self.eumelanin, self.pheomelanin, 0.0) if melanin else self.sigma_a
        kernels = _kernels(self.bessel, melanin, self.cross_section == "random")
        return kernels, (self.eta, pigment, self.beta_m, self.beta_n, self.alpha_deg, self.aspect)

    def eval_pdf(self, ctx, si, wo, active=True):
        (eval_pdf, _), args = self._args()
        n = dr.width(si.wi)
        m = _bucket(n)
        *out, flag = eval_pdf(_pad(si.wi, m), _pad(wo, m), *args)
        _raise_if_failed(flag, self)
        r, g, b, density = (_cut(x, n) for x in out)
        return dr.select(active, mi.Color3f(r, g, b), 0.0), dr.select(active, density, 0.0)

    def eval(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[0]

    def pdf(self, ctx, si, wo, active=True):
        return self.eval_pdf(ctx, si, wo, active)[1]

    def sample(self, ctx, si, sample1, sample2, active=True):
        (_, sample), args = self._args()
        n = dr.width(si.wi)
        m = _bucket(n)
        *out, flag = sample(_pad(si.wi, m), _pad(sample1, m), _pad(sample2, m), *args)
        _raise_if_failed(flag, self)
        x, y, z, density, w_r, w_g, w_b = (_cut(v, n) for v in out)
        bs = dr.zeros(mi.BSDFSample3f)
        bs.wo = mi.Vector3f(x, y, z)
        bs.pdf = dr.select(active, density, 0.0)
        bs.eta = 1.0
        bs.sampled_type = mi.UInt32(+mi.BSDFFlags.GlossyTransmission)
        bs.sampled_component = mi.UInt32(0)
        return bs, dr.select(active & (density > 0), mi.Color3f(w_r, w_g, w_b), 0.0)

    def traverse(self, callback):
        flags = mi.ParamFlags.Differentiable
        callback.put("eta", self.eta, flags)
        if self.sigma_a is not None:
            callback.put("sigma_a", self.sigma_a, flags)
        else:
            callback.put("eumelanin", self.eumelanin, flags)
            callback.put("pheomelanin", self.pheomelanin, flags)
        callback.put("longitudinal_roughness", self.beta_m, flags)
        callback.put("azimuthal_roughness", self.beta_n, flags)
        callback.put("scale_tilt", self.alpha_deg, flags)
        if self.cross_section == "random":
            callback.put("aspect", self.aspect, flags)

    def parameters_changed(self, keys):
        pass

    def to_string(self):
        return f"HairjaxBSDF[bessel={self.bessel}, cross_section={self.cross_section}]"


def register():
    """Register the plugin as "hairjax" for the current Mitsuba variant, and :func:`enable`."""
    if mi.variant() is None:
        raise RuntimeError(
            "set a Mitsuba variant first (e.g. mi.set_variant('llvm_ad_rgb')), then register()"
        )
    enable()
    mi.register_bsdf("hairjax", lambda props: HairjaxBSDF(props))


register()
