"""Fitting filter parameters by least squares (jaxopt and optimistix), from global to per pixel.

- ``fit(denoiser, frames, references, ...) -> FitResult`` (``core``), whose ``.denoiser`` is
  the fitted denoiser (save it with ``jaxdenoise.save``), ``evaluate``;
- losses in residual and scalar form (``losses``), parameterisations (``parameterisation``),
  solvers by name (``solvers``), model selection (``select``).
The ideal linear filter (the lower bound of linear filters of a support) is ``jaxdenoise.ideal``.
"""

from .core import FitResult, evaluate, fit, resolve, stack
from .losses import LOSSES
from .parameterisation import DEFAULT_BOUNDS, KINDS
from .select import Selection, select_model
from .solvers import SOLVERS

__all__ = ["fit", "evaluate", "FitResult", "resolve", "stack", "LOSSES", "KINDS",
           "DEFAULT_BOUNDS", "SOLVERS", "select_model", "Selection"]
