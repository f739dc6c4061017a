"""Fitting filter parameters by least squares (jaxopt and optimistix), from global to per pixel.

- ``fit(method, frames, references, ...) -> FitResult`` (``core``), ``evaluate``;
- losses in residual and scalar form (``losses``), parameterisations (``parameterisation``),
  solvers by name (``solvers``), model selection (``select``), saved parameters (``store``).
The ideal linear filter (the lower bound of linear filters of a support) is ``jaxdenoise.ideal``.
"""

from .core import FitResult, evaluate, fit, resolve, stack
from .losses import LOSSES
from .parameterisation import DEFAULT_BOUNDS, KINDS
from .select import Selection, select_model
from .solvers import SOLVERS
from .store import load_params, save_params

__all__ = ["fit", "evaluate", "FitResult", "resolve", "stack", "LOSSES", "KINDS",
           "DEFAULT_BOUNDS", "SOLVERS", "select_model", "Selection", "load_params",
           "save_params"]
