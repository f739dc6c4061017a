"""tracer: a wavefront CPU path tracer on embreex (Embree 4), numpy only.

Python API: ``render(scene, spp=, width=, height=, ...) -> Render``, ``render_sequence``,
``scenes()`` (name -> one-line description). The ``tracer`` command is ``tracer.cli``.
"""

from .render import Render, render, render_sequence
from .scenes import scene_names as scenes

__all__ = ["Render", "render", "render_sequence", "scenes"]
