"""Differentiable cross filters: one normalised weighted sum (``core``), its edge-stopping
factors (``factors``) and the named configurations built from them (``named``)."""

from ..kernels import kernel_path
from .core import Plan, Tap, weighted_sum
from ..color import luminance
from .factors import FACTORS, FilterError, depth_gradient, gauss3x3
from .named import (B3, PARAM_FACTOR, SVGF_DEFAULTS, SVGF_FACTORS, atrous, atrous_reach,
                    atrous_schedule, b3_taps, bilateral, cross_filter, dense_taps, gaussian,
                    infer_factors, joint_bilateral, line_taps, pass_reach, svgf_spatial)

__all__ = ["Plan", "Tap", "weighted_sum", "kernel_path", "FACTORS", "FilterError", "depth_gradient",
           "gauss3x3", "luminance", "B3", "PARAM_FACTOR", "SVGF_DEFAULTS", "SVGF_FACTORS", "atrous",
           "atrous_reach", "atrous_schedule", "pass_reach", "b3_taps", "bilateral", "cross_filter", "dense_taps", "gaussian",
           "infer_factors", "joint_bilateral", "line_taps", "svgf_spatial"]
