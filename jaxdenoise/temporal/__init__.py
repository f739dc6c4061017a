"""Temporal filtering: reprojection, SVGF accumulation, TAA, whole sequences as one scan."""
