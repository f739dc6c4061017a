"""Reproducible studies: each `python -m studies.NAME` writes studies/results/NAME.md and PNGs."""
