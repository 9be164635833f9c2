"""Fitting fiber parameters to measured far-field lobes with optimistix (``docs/fitting.md``).

The model of a reading is ``scale * bcsdf_far(params, wo, wi)[channel]`` (wo the detector,
wi the light). The fit minimises sum_k rho(r_k^2), r_k = (model_k - value_k) / sigma_k, over a
well-conditioned vector z (:mod:`._parameters`). The modules, in the order the data flow:

- :mod:`._layout`: the samples in rows of equal detector inclination (:class:`FitProblem`);
- :mod:`._model`: the far-field kernel on that layout, with a structured Jacobian;
- :mod:`._parameters`: the vector z and its map to physical parameters;
- :mod:`._solve`: residuals, robust losses and one optimistix solve;
- :mod:`._screen`: initial guesses from a coarse grid on a subsample;
- :mod:`._core`: the pipeline in JAX (screen, solve from every start, pick the best);
- :mod:`._result`: standard errors, the verdict, :class:`FitResult`;
- :mod:`._api`: the entry points.
"""

from ._api import FitObjective as FitObjective
from ._api import fit as fit
from ._api import fit_batch as fit_batch
from ._api import fit_objective as fit_objective
from ._api import fit_solve as fit_solve
from ._layout import FitProblem as FitProblem
from ._layout import RowGeometry as RowGeometry
from ._layout import default_sigma as default_sigma
from ._layout import fit_problem as fit_problem
from ._layout import stack_problems as stack_problems
from ._model import _far_field_rows_plain as _far_field_rows_plain
from ._model import far_field_rows as far_field_rows
from ._result import FitResult as FitResult
