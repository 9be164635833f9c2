"""Array type aliases of the public API (jaxtyping), for signatures and documentation.

Shapes: ``*batch`` are leading axes that broadcast together; ``channels`` is sigma_a's
trailing axis (3 for RGB, or one per wavelength). The hints are not checked at run time.
"""

from jaxtyping import Array, ArrayLike, Float

Direction = Float[ArrayLike, "*batch 3"]  # a unit vector in pbrt's frame (x along the fiber)
Offset = Float[ArrayLike, "*batch"]  # h = sin(gamma_i) in [-1, 1]
Angle = Float[ArrayLike, "*batch"]  # radians
Scalar = Float[ArrayLike, "*batch"]
Channels = Float[ArrayLike, "*batch channels"]  # per-channel input (sigma_a, a colour)
Spectrum = Float[ArrayLike, "*batch wavelengths"]
BCSDFValue = Float[Array, "*batch channels"]
PerChannel = Float[Array, "*batch channels"]
PerSample = Float[Array, "*batch"]
RGB = Float[Array, "*batch 3"]
Uniforms = Float[ArrayLike, "*batch 4"]  # the four uniforms of hairjax.sample
UnitVector = Float[Array, "*batch 3"]
