"""Temporal filtering of frame sequences: reprojection through motion vectors, SVGF (Schied et
al. 2017) and TAA (Karis 2014; Salvi 2016), a whole sequence as one ``jax.lax.scan``.

``filter_sequence(frames, params, SequenceConfig(SVGFConfig(), TAAConfig()))`` filters a list of
Frames (each with color, albedo, normal, depth, motion; objectid when available);
``run_sequence`` is the jitted, differentiable core over stacked frames (``stack_frames``);
``fit_sequence`` fits its parameters (alpha, the filter's sigmas, TAA's) on whole sequences with
``jaxdenoise.fit``.
"""

from .fitting import SequenceMethod, evaluate_sequence, fit_sequence
from .reproject import Geometry, ReprojectConfig, Reprojected, geometry_of, reproject
from .sequence import (SequenceConfig, default_params, filter_sequence, run_sequence,
                       stack_frames)
from .svgf import SVGFConfig, SVGFState, svgf_default_params, svgf_init, svgf_step
from .taa import TAAConfig, TAAState, taa_default_params, taa_init, taa_step

__all__ = ["SequenceMethod", "evaluate_sequence", "fit_sequence",
           "Geometry", "ReprojectConfig", "Reprojected", "geometry_of", "reproject",
           "SequenceConfig", "default_params", "filter_sequence", "run_sequence", "stack_frames",
           "SVGFConfig", "SVGFState", "svgf_default_params", "svgf_init", "svgf_step",
           "TAAConfig", "TAAState", "taa_default_params", "taa_init", "taa_step"]
