"""Temporal filtering of frame sequences: reprojection through motion vectors, SVGF (Schied et
al. 2017) and TAA (Karis 2014; Salvi 2016), a whole sequence as one ``jax.lax.scan``.

Every temporal denoiser has ``init(frame) -> state`` and ``step(state, frame) -> (state,
Denoised)`` (``base.Temporal``); ``filter_sequence(Chain((SVGF(), TAA())), frames)`` filters a
list of Frames (each with color, albedo, normal, depth, motion; objectid and jitter when
available); ``run_sequence`` is the jitted, differentiable core over stacked frames
(``stack_frames``); ``fit_sequence`` fits a temporal denoiser's leaves (alpha, the filter's
sigmas, TAA's) on whole sequences with ``jaxdenoise.fit``.
"""

from .base import Temporal
from .fitting import Strips, evaluate_sequence, fit_sequence
from .reproject import Geometry, ReprojectConfig, Reprojected, geometry_of, reproject
from .sequence import Chain, filter_sequence, run_sequence, stack_frames
from .svgf import SVGF, SVGFConfig, SVGFState
from .taa import TAA, TAAConfig, TAAState

__all__ = ["Temporal", "Strips", "evaluate_sequence", "fit_sequence",
           "Geometry", "ReprojectConfig", "Reprojected", "geometry_of", "reproject",
           "Chain", "filter_sequence", "run_sequence", "stack_frames",
           "SVGF", "SVGFConfig", "SVGFState", "TAA", "TAAConfig", "TAAState"]
