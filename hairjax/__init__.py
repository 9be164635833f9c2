"""hairjax: differentiable light scattering from single fibers, on the projected 2D formulation."""

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from . import _compile
from . import converged as converged
from . import export as export
from . import io as io
from ._attenuation import attenuation as attenuation
from ._attenuation import attenuation_residual as attenuation_residual
from ._attenuation import exit_azimuth as exit_azimuth
from ._azimuthal import azimuthal_scale as azimuthal_scale
from ._bcsdf import bcsdf as bcsdf
from ._bcsdf import bcsdf_far as bcsdf_far
from ._bcsdf import bcsdf_value_and_grad as bcsdf_value_and_grad
from ._chunked import chunked as chunked
from ._chunked import chunked_value_and_grad as chunked_value_and_grad
from ._color import color_from_sigma_a as color_from_sigma_a
from ._color import fiber_albedo as fiber_albedo
from ._color import fiber_color as fiber_color
from ._color import sigma_a_from_blender as sigma_a_from_blender
from ._color import sigma_a_from_color as sigma_a_from_color
from ._color import sigma_a_from_dye as sigma_a_from_dye
from ._color import sigma_a_from_fiber_color as sigma_a_from_fiber_color
from ._color import sigma_a_from_melanin as sigma_a_from_melanin
from ._compile import compiler_options as compiler_options
from ._cross_section import Circle as Circle
from ._cross_section import Ellipse as Ellipse
from ._fit import FitProblem as FitProblem
from ._fit import FitResult as FitResult
from ._fit import fit as fit
from ._fit import fit_batch as fit_batch
from ._fit import fit_objective as fit_objective
from ._fit import fit_problem as fit_problem
from ._fit import fit_solve as fit_solve
from ._fresnel import fresnel as fresnel
from ._fresnel import fresnel_components as fresnel_components
from ._longitudinal import longitudinal_variance as longitudinal_variance
from ._params import HairParams as HairParams
from ._projection import anti_bravais_index as anti_bravais_index
from ._projection import bravais_index as bravais_index
from ._sampling import pdf as pdf
from ._sampling import sample as sample
from ._select import ModelConfig as ModelConfig
from ._select import select_model as select_model
from ._simulate import add_noise as add_noise
from ._simulate import scan_geometry as scan_geometry
from ._simulate import simulate as simulate
from ._spectral import spectrum_to_rgb as spectrum_to_rgb
from ._spectral import spectrum_to_rgb_matrix as spectrum_to_rgb_matrix
from .io import Measurements as Measurements

try:
    __version__ = _version("hairjax")
except PackageNotFoundError:  # running from a source tree
    __version__ = "0.0.0+unknown"

# jax's persistent compilation cache, unless the process chose one or HAIRJAX_CACHE=off
# (hairjax._compile.use_persistent_cache; docs/performance.md, "First use").
_compile.use_persistent_cache()
