"""The demo's fiber: the main job end to end on a typical brown hair.

``hairjax demo`` simulates goniophotometer lobes of a typical brown human hair, fits them with
no initial guess, prints true and fitted values with their 1-sigma errors and the time taken,
and writes a figure (:func:`hairjax.plot.plot_fit`).
"""

from __future__ import annotations

from ._params import _DEFAULT_SIGMA_A, HairParams

# A typical brown human hair: eumelanin 1.3 (pbrt's "brown"), sigma_a = 1.3 (0.419, 0.697,
# 1.37) per unit radius; eta 1.55 (keratin); Marschner 2003's R lobe shift 2 alpha ~ 5 deg;
# roughness in pbrt's typical range.
BROWN_HAIR = dict(eta=1.55, sigma_a=_DEFAULT_SIGMA_A, beta_m=0.25, beta_n=0.3, alpha_deg=2.5)
BROWN_SCALE = 2.5  # the "unknown" calibration factor of the simulated instrument


def brown_hair() -> HairParams:
    """The demo's fiber as :class:`HairParams` (tilt in radians)."""
    return HairParams.from_degrees(**BROWN_HAIR)
