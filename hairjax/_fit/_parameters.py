"""The fit's parameter vector z and its map to physical parameters (docs/fitting.md).

The fit minimises over a well-conditioned vector z (each entry O(1) and without flat regions):

    eta = 1 + exp(z_eta)           sigma_a = exp(z_sigma)       (or melanin: c = exp(z_c))
    beta = 1 / (1 + exp(-z_beta))  (beta_m and beta_n; ~ log beta for small beta)
    alpha = z_alpha (radians)      scale = exp(z_scale)
    aspect = exp(z_aspect)         rotation = z_rotation (radians)

An elliptical section (``section="ellipse"``, or ``"random"`` for the random orientation,
which has no rotation) is the equal-area ellipse ``Ellipse(aspect ** -0.5, aspect ** 0.5,
rotation)``: log-aspect is symmetric about the circle, and the rotation (period pi) enters
only through the ellipse's axes. The map is two-to-one ((k, rho) and (1 / k, rho + pi / 2) are
the same ellipse); results are reported in the canonical form aspect <= 1
(:func:`canonical_shape`).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._color import eumelanin_spectrum, pheomelanin_spectrum
from .._params import FIELDS
from .._pigments import EUMELANIN_SIGMA_A, PHEOMELANIN_SIGMA_A
from .._validate import choice_option

ABSORPTIONS = ("sigma_a", "melanin")
PARAMETERS = FIELDS + ("scale",)
MELANIN_PARAMETERS = ("eta", "eumelanin", "pheomelanin", "beta_m", "beta_n", "alpha", "scale")
MELANIN = ("eumelanin", "pheomelanin")
SECTIONS = ("circle", "ellipse", "random")
SHAPE_PARAMETERS = {"circle": (), "ellipse": ("aspect", "rotation"), "random": ("aspect",)}


def parameter_names(absorption, section):
    """The fit's parameter names, in the order of z."""
    return (MELANIN_PARAMETERS if absorption == "melanin" else PARAMETERS) + SHAPE_PARAMETERS[section]


class ParameterVector(eqx.Module):
    """Static description of the fit's parameter vector z: its slots, which are free, the absorption model."""

    absorption: str = eqx.field(static=True)
    num_channels: int = eqx.field(static=True)
    free: tuple = eqx.field(static=True)  # group names
    melanin_basis: tuple | None = eqx.field(static=True)  # ((C,), (C,)) coefficients
    section: str = eqx.field(static=True, default="circle")

    @property
    def groups(self):
        names = parameter_names(self.absorption, self.section)
        sizes = {"sigma_a": self.num_channels}
        out, k = {}, 0
        for n in names:
            out[n] = tuple(range(k, k + sizes.get(n, 1)))
            k += sizes.get(n, 1)
        return out

    @property
    def size(self):
        return sum(len(v) for v in self.groups.values())

    @property
    def free_index(self):
        return tuple(i for n, idx in self.groups.items() if n in self.free for i in idx)

    def labels(self):
        out = []
        for n, idx in self.groups.items():
            out += [n] if len(idx) == 1 else [f"{n}[{k}]" for k in range(len(idx))]
        return out

    def to_physical(self, z):
        """Physical parameters (dict of arrays) from the full vector z (..., size)."""
        g = self.groups
        at = lambda n: z[..., g[n][0]]  # noqa: E731
        out = {
            "eta": 1.0 + jnp.exp(at("eta")),
            "beta_m": jax.nn.sigmoid(at("beta_m")),
            "beta_n": jax.nn.sigmoid(at("beta_n")),
            "alpha": at("alpha"),
            "scale": jnp.exp(at("scale")),
        }
        if self.absorption == "melanin":
            eu, ph = jnp.exp(at("eumelanin")), jnp.exp(at("pheomelanin"))
            b_eu, b_ph = (jnp.asarray(b, z.dtype) for b in self.melanin_basis)
            out["eumelanin"], out["pheomelanin"] = eu, ph
            out["sigma_a"] = eu[..., None] * b_eu + ph[..., None] * b_ph
        else:
            out["sigma_a"] = jnp.exp(z[..., g["sigma_a"][0] : g["sigma_a"][-1] + 1])
        if "aspect" in g:
            out["aspect"] = jnp.exp(at("aspect"))
        if "rotation" in g:
            out["rotation"] = at("rotation")
        return out

    def from_physical(self, phys, dtype):
        """The vector z from a dict of physical values (numbers or arrays; NumPy)."""
        z = np.zeros(self.size)
        g = self.groups
        z[g["eta"][0]] = math.log(max(float(phys["eta"]) - 1.0, 1e-6))
        for n in ("beta_m", "beta_n"):
            b = min(max(float(phys[n]), 1e-6), 1.0 - 1e-6)
            z[g[n][0]] = math.log(b / (1.0 - b))
        z[g["alpha"][0]] = float(phys["alpha"])
        z[g["scale"][0]] = math.log(max(float(phys["scale"]), 1e-300))
        if self.absorption == "melanin":
            z[g["eumelanin"][0]] = math.log(max(float(phys["eumelanin"]), 1e-6))
            z[g["pheomelanin"][0]] = math.log(max(float(phys["pheomelanin"]), 1e-6))
        else:
            s = np.broadcast_to(np.asarray(phys["sigma_a"], dtype=float), (self.num_channels,))
            z[g["sigma_a"][0] : g["sigma_a"][-1] + 1] = np.log(np.maximum(s, 1e-6))
        if "aspect" in g:
            z[g["aspect"][0]] = math.log(float(phys["aspect"]))
        if "rotation" in g:
            z[g["rotation"][0]] = float(phys["rotation"])
        return jnp.asarray(z, dtype)


def _melanin_basis(num_channels, wavelengths):
    if wavelengths is None:
        if num_channels != 3:
            raise ValueError(
                f"absorption='melanin' needs 3 (RGB) channels or wavelengths=, got {num_channels} channels"
            )
        return (tuple(EUMELANIN_SIGMA_A), tuple(PHEOMELANIN_SIGMA_A))
    wl = np.asarray(wavelengths, dtype=float)
    if wl.shape != (num_channels,):
        raise ValueError(
            f"wavelengths must have one entry per channel ({num_channels}), got shape {wl.shape}"
        )
    if not np.all((wl >= 360) & (wl <= 780)):
        raise ValueError("wavelengths must be in [360, 780] nm")
    return (
        tuple(float(x) for x in eumelanin_spectrum(jnp.asarray(wl))),
        tuple(float(x) for x in pheomelanin_spectrum(jnp.asarray(wl))),
    )


def parameter_vector(num_channels, *, free, absorption, wavelengths, section="circle") -> ParameterVector:
    choice_option("absorption", absorption, ABSORPTIONS)
    choice_option("cross_section", section, SECTIONS)
    names = parameter_names(absorption, section)
    if isinstance(free, str):
        free = tuple(x.strip() for x in free.split(",") if x.strip())
    free = tuple(free)
    for f in free:
        if f not in names:
            raise ValueError(
                f"free entries must be among {names} (absorption={absorption!r}, "
                f"cross_section={section!r}), got {f!r}"
            )
    if not free:
        raise ValueError("free must name at least one parameter")
    basis = _melanin_basis(num_channels, wavelengths) if absorption == "melanin" else None
    return ParameterVector(absorption, num_channels, tuple(n for n in names if n in free), basis, section)


def canonical_shape(phys, phys_jac):
    """The fitted shape in its canonical form, in place: aspect = minor / major <= 1, the
    rotation that of the major axis, in [-pi/2, pi/2) (the aspect k at rotation rho is the
    aspect 1 / k at rho + pi / 2, and rho has period pi). The Jacobians follow the map."""
    if "aspect" not in phys:
        return
    k = float(phys["aspect"])
    if k > 1.0:
        phys["aspect"] = np.asarray(1.0 / k)
        phys_jac["aspect"] = -np.asarray(phys_jac["aspect"]) / (k * k)
    if "rotation" in phys:
        r = float(phys["rotation"]) + (0.5 * math.pi if k > 1.0 else 0.0)
        phys["rotation"] = np.asarray(r - math.pi * math.floor(r / math.pi + 0.5))


def canonical_z(spec, z_free):
    """Free z vectors (S, nf) of starts with the shape in canonical form (z_aspect <= 0), and
    the position of the rotation among the free entries (None without it), whose differences
    are to be taken modulo pi."""
    z = np.array(z_free, dtype=float)
    free = list(spec.free_index)
    at = {
        name: free.index(spec.groups[name][0])
        for name in ("aspect", "rotation")
        if name in spec.groups and spec.groups[name][0] in free
    }
    if "aspect" in at:
        flip = z[:, at["aspect"]] > 0
        z[:, at["aspect"]] = -np.abs(z[:, at["aspect"]])
        if "rotation" in at:
            z[:, at["rotation"]] += np.where(flip, 0.5 * math.pi, 0.0)
    return z, at.get("rotation")
