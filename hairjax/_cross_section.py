"""Fiber cross-sections: the unit circle, and ellipses (docs/cross_sections.md §1, §4).

The section is a pytree argument of the kernels and the BCSDF. Its type is static: a
:class:`Circle` runs the circular kernels, an :class:`Ellipse` the exact 2D trace of
:mod:`hairjax._ellipse`, whatever its semi-axes (``Ellipse(1, 1)`` equals ``Circle()`` to
rounding, through the general trace). The semi-axes and the rotation are arrays, so a new
value never recompiles and gradients flow to them.

Conventions (docs/cross_sections.md §4): lengths are in the units of the semi-axes, and
``sigma_a`` is per that unit (``Ellipse(1, 1)`` is the unit circle); ``a`` lies along the
frame's y axis and ``b`` along z at ``rotation = 0``, and ``rotation`` turns the ellipse about
the fiber axis from y toward z. The offset h is normalised by the half-width of the section's
shadow across the incident ray, so h in [-1, 1] spans the fiber for every orientation, and the
far field averages over h per intercepted width.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._ellipse import Vec, half_width
from ._safe import safe_atan2
from ._validate import FINITE, POSITIVE, check, range_problem, range_rule

# The number of orientations the random orientation averages over (trapezoidal rule on the
# period pi of the rotation; docs/cross_sections.md §4 measures its accuracy).
ORIENTATIONS = 16


class Circle(eqx.Module):
    """The unit circle: the cross-section of every peer renderer, and hairjax's default."""


def _concrete(x):
    """x as a NumPy array if its value is known now (not a tracer), else None."""
    try:
        return np.asarray(x)
    except Exception:  # a tracer: its value is checked in the program instead
        return None


class Ellipse(eqx.Module):
    """An elliptical cross-section (y / a)^2 + (z / b)^2 = 1, turned by ``rotation`` about the axis.

    Attributes:
      a: semi-axis along the frame's y axis at rotation 0, > 0 (in the length unit of sigma_a).
      b: semi-axis along z at rotation 0, > 0. ``Ellipse(1, aspect)`` is Cycles' convention
        (semi-major axis = curve radius); ``Ellipse(1 / sqrt(k), sqrt(k))`` has the unit
        circle's area for aspect b / a = k.
      rotation: radians, turning the ellipse from y toward z; ``None`` for a random
        orientation: every result is then the average over the rotation weighted by the
        intercepted width (``orientations`` nodes of the trapezoidal rule over its period pi,
        placed relative to the incident direction, so that the average depends on the
        relative azimuths alone).
      orientations: static, the number of those nodes.

    a, b and rotation are arrays (leading axes broadcast like the fields of
    :class:`hairjax.HairParams`) and differentiable. Concrete values out of range raise a
    ``ValueError`` here; traced ones are checked where the section is used.
    """

    a: jnp.ndarray
    b: jnp.ndarray
    rotation: jnp.ndarray | None
    orientations: int = eqx.field(static=True)

    def __init__(self, a, b, rotation=0.0, *, orientations: int = ORIENTATIONS):
        self.a = jnp.asarray(a)
        self.b = jnp.asarray(b)
        self.rotation = None if rotation is None else jnp.asarray(rotation)
        if not isinstance(orientations, int) or isinstance(orientations, bool) or orientations < 1:
            raise ValueError(f"orientations must be a Python int >= 1, got {orientations!r}")
        self.orientations = orientations

    def __check_init__(self):
        for name, rng in _RANGES:
            value = getattr(self, name)
            concrete = None if value is None else _concrete(value)
            if concrete is not None:
                problem = range_problem(concrete, rng, f"cross_section.{name}")
                if problem:
                    raise ValueError(problem)

    @property
    def aspect(self):
        """b / a (Cycles' "Aspect Ratio" is minor / major: min(a, b) / max(a, b))."""
        return self.b / self.a

    @property
    def random_orientation(self) -> bool:
        return self.rotation is None


_RANGES = (("a", POSITIVE), ("b", POSITIVE), ("rotation", FINITE))
CROSS_SECTIONS = (Circle, Ellipse)


def check_cross_section(cross_section):
    """Structural check (a Circle or an Ellipse instance), at trace time."""
    if not isinstance(cross_section, CROSS_SECTIONS):
        raise ValueError(
            f"cross_section must be hairjax.Circle() or hairjax.Ellipse(a, b, rotation), got {cross_section!r}"
        )
    return cross_section


def section_rules(cross_section):
    """The run-time (bad, message) rules of an ellipse's values (none for the circle)."""
    if isinstance(cross_section, Circle):
        return []
    rules = []
    for name, rng in _RANGES:
        value = getattr(cross_section, name)
        if value is not None:
            rules.append(range_rule(rng)(value, f"cross_section.{name}"))
    return rules


def validated(cross_section):
    """The section with its values checked in the program (named as ``cross_section.a`` etc.)."""
    check_cross_section(cross_section)
    if isinstance(cross_section, Circle):
        return cross_section
    fields = {}
    for name, rng in _RANGES:
        value = getattr(cross_section, name)
        fields[name] = None if value is None else check(value, range_rule(rng), f"cross_section.{name}")
    return _rebuild(cross_section, **fields)


def _rebuild(e: Ellipse, **fields):
    """An Ellipse with some fields replaced, skipping __init__ (the values may be traced)."""
    new = object.__new__(Ellipse)
    for name in ("a", "b", "rotation", "orientations"):
        object.__setattr__(new, name, fields.get(name, getattr(e, name)))
    return new


def orientation_nodes(e: Ellipse, dtype):
    """psi_k, the incident azimuths in the ellipse's axes of the trapezoidal rule over [0, pi)
    (midpoints), as an array."""
    k = e.orientations
    return jnp.asarray(np.pi * (np.arange(k) + 0.5) / k, dtype)


def local_direction(cos_phi, sin_phi, rotation) -> Vec:
    """The unit direction of azimuth phi, in the axes of an ellipse turned by ``rotation``."""
    c, s = jnp.cos(rotation), jnp.sin(rotation)
    return Vec(cos_phi * c + sin_phi * s, sin_phi * c - cos_phi * s)


def orientations(e: Ellipse, cos_phi, sin_phi):
    """The random orientation's nodes: (w, section, weight) with a leading axis of orientations.

    The nodes are placed relative to the incident direction: at node k the incident azimuth in
    the ellipse's axes is psi_k (:func:`orientation_nodes`), i.e. the ellipse is turned by
    phi - psi_k. The average is then a function of the relative azimuths alone, exactly, as the
    random orientation is, whatever frame the directions are given in. ``w``: the incident
    direction in the axes of each turned ellipse, (cos psi_k, sin psi_k); ``section``: the
    ellipse at each node (the semi-axes with a leading axis of one, the rotations phi - psi_k);
    ``weight``: the normalised half-widths of the shadow (the intercepted widths), summing to 1
    over the leading axis. ``cos_phi`` and ``sin_phi`` have the full sample shape.
    """
    cos_phi, sin_phi = jnp.asarray(cos_phi), jnp.asarray(sin_phi)
    dtype = jnp.result_type(cos_phi, e.a, e.b)
    shape = jnp.broadcast_shapes(cos_phi.shape, jnp.shape(e.a), jnp.shape(e.b))
    psi = orientation_nodes(e, dtype).reshape((-1,) + (1,) * len(shape))
    w = Vec(
        jnp.broadcast_to(jnp.cos(psi), psi.shape[:1] + shape),
        jnp.broadcast_to(jnp.sin(psi), psi.shape[:1] + shape),
    )
    inner = _rebuild(e, a=e.a[None], b=e.b[None], rotation=safe_atan2(sin_phi, cos_phi) - psi)
    weight = half_width(inner.a, inner.b, w)
    return w, inner, weight / jnp.sum(weight, axis=0, keepdims=True)


def over_orientations(e: Ellipse, cos_phi, sin_phi, evaluate):
    """``evaluate(w, e)`` in the ellipse's axes, or, for the random orientation, its average over
    the rotation weighted by the half-width of the shadow (the intercepted width).

    ``cos_phi`` and ``sin_phi`` have the full sample shape (that of the results, without
    channels). ``evaluate`` returns a pytree of arrays. For the random orientation it is called
    once with a leading axis of orientations on ``w`` and on the section's semi-axes, against
    which the other sample arrays broadcast (:func:`orientations`); the average removes that axis.
    """
    if not e.random_orientation:
        return evaluate(local_direction(cos_phi, sin_phi, e.rotation), e)
    w, inner, weight = orientations(e, cos_phi, sin_phi)

    def average(x):
        return jnp.sum(x * weight.reshape(weight.shape + (1,) * (x.ndim - weight.ndim)), axis=0)

    return jax.tree.map(average, evaluate(w, inner))
