"""Fiber parameters as a pytree (``equinox.Module``)."""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._pigments import DEFAULT_EUMELANIN, EUMELANIN_SIGMA_A
from ._validate import BETA, ETA, FINITE, NONNEGATIVE, POSITIVE, check, range_problem, range_rule

# The names of HairParams' fields, in order: every place that lists them reads this.
FIELDS = ("eta", "sigma_a", "beta_m", "beta_n", "alpha")

# pbrt-v3/v4's default hair: eumelanin concentration 1.3 times pbrt's eumelanin coefficients.
_DEFAULT_SIGMA_A = tuple(DEFAULT_EUMELANIN * c for c in EUMELANIN_SIGMA_A)


class HairParams(eqx.Module):
    """Parameters of one fiber (or a batch of fibers, with leading axes).

    Attributes:
      eta: refractive index of the fiber (relative to the medium outside), >= 1.
      sigma_a: absorption coefficient per unit fiber radius, >= 0, with a trailing channel
        axis (3 for RGB, or any number of wavelengths). A scalar becomes one channel.
      beta_m: longitudinal roughness in (0, 1] (Chiang 2016 / pbrt).
      beta_n: azimuthal roughness in (0, 1].
      alpha: cuticle scale tilt, radians (pbrt and Mitsuba take degrees: use ``alpha_deg``
        at the boundary, e.g. :meth:`from_degrees`).

    All fields are arrays, so a new value never recompiles a jitted function, and gradients
    flow to every field.

    Construction from concrete values checks them against :data:`VALUE_RANGES` and raises a
    ``ValueError`` naming the field and its range. Traced values (under ``jit``, ``vmap``,
    ``grad``) are checked where the parameters are used, inside the program. A pytree that
    jax rebuilds (``jax.tree.map``, ``eqx.tree_at``, gradients and cotangents, which may be
    negative or zero) is not a construction and is not checked.
    """

    eta: jnp.ndarray
    sigma_a: jnp.ndarray
    beta_m: jnp.ndarray
    beta_n: jnp.ndarray
    alpha: jnp.ndarray

    def __init__(self, eta=1.55, sigma_a=_DEFAULT_SIGMA_A, beta_m=0.3, beta_n=0.3, alpha=math.radians(2.0)):
        self.eta = jnp.asarray(eta)
        sigma_a = jnp.asarray(sigma_a)
        self.sigma_a = sigma_a[None] if sigma_a.ndim == 0 else sigma_a
        self.beta_m = jnp.asarray(beta_m)
        self.beta_n = jnp.asarray(beta_n)
        self.alpha = jnp.asarray(alpha)

    def __check_init__(self):
        problems = [m for m in (_construction_problem(getattr(self, k), k) for k in FIELDS) if m]
        if problems:
            raise ValueError("; ".join(problems))

    @classmethod
    def from_degrees(cls, *, eta=1.55, sigma_a=_DEFAULT_SIGMA_A, beta_m=0.3, beta_n=0.3, alpha_deg=2.0):
        """Construct with the tilt in degrees, as pbrt, Mitsuba and Blender take it."""
        return cls(eta, sigma_a, beta_m, beta_n, jnp.deg2rad(jnp.asarray(alpha_deg)))

    @property
    def num_channels(self) -> int:
        return self.sigma_a.shape[-1]


# The allowed range of every physical value a user can give: the fields of HairParams, and
# what fits and result files add (the fit's overall scale, melanin concentrations, the tilt
# in degrees, an elliptical section's aspect and rotation). One table for the run-time checks
# below, fit starts, result files and the CLI.
VALUE_RANGES = {
    "eta": ETA,
    "sigma_a": NONNEGATIVE,
    "beta_m": BETA,
    "beta_n": BETA,
    "alpha": FINITE,
    "alpha_deg": FINITE,
    "scale": POSITIVE,
    "eumelanin": NONNEGATIVE,
    "pheomelanin": NONNEGATIVE,
    "aspect": POSITIVE,
    "rotation": FINITE,
    "rotation_deg": FINITE,
}
_FIELD_RULES = tuple((name, range_rule(VALUE_RANGES[name])) for name in FIELDS)


def _construction_problem(value, name):
    """The message for a concrete ``value`` of field ``name`` outside its range, else None
    (also None for a tracer: its check is in the program, :func:`params_rules`)."""
    if isinstance(value, jax.core.Tracer):
        return None
    v = np.asarray(value, dtype=float)
    rng = VALUE_RANGES[name]
    bad = ~(np.isfinite(v) & rng.inside(v))
    if not bad.any():
        return None
    shown = v if v.size == 1 else v[bad][:4]  # a batch: the first few values outside
    message = range_problem(shown.reshape(()) if v.size == 1 else shown, rng, f"HairParams.{name}")
    return message if v.size == 1 else f"{message} ({int(bad.sum())} of {v.size} values)"


@functools.cache
def _treedef():
    return jax.tree.structure(HairParams())


def unchecked(eta, sigma_a, beta_m, beta_n, alpha) -> HairParams:
    """A :class:`HairParams` of values that are not parameters, such as gradients and
    cotangents (a derivative may be negative, or zero where a parameter must be positive):
    built as jax rebuilds a pytree, without the range check of construction."""
    return jax.tree.unflatten(_treedef(), [eta, sigma_a, beta_m, beta_n, alpha])


def value_problems(values: dict, prefix: str = "", names: dict = None):
    """Host-side range check of physical values (numbers or arrays) keyed as :data:`VALUE_RANGES`.

    Returns the messages of the values out of range, each naming ``prefix + name`` (or
    ``names[key]``) and its range; keys not in the table are left to the caller.
    """
    names = names or {}
    found = (
        range_problem(v, VALUE_RANGES[k], names.get(k, prefix + k))
        for k, v in values.items()
        if k in VALUE_RANGES
    )
    return [m for m in found if m]


def params_rules(params: HairParams):
    """The (bad, message) rules of every field, for :func:`hairjax._validate.checked`."""
    return [rule(getattr(params, name), f"params.{name}") for name, rule in _FIELD_RULES]


def validate_params(params: HairParams) -> HairParams:
    """Return ``params`` with run-time checks that name the offending field and its range."""
    return HairParams(*(check(getattr(params, name), rule, f"params.{name}") for name, rule in _FIELD_RULES))
