"""tracer: a wavefront CPU path tracer on embreex (Embree 4), numpy only.

Python API: ``render(scene, spp=, width=, height=, ...) -> Render``, ``render_sequence``,
``scenes()`` (name -> one-line description), ``halton_jitter(frame)`` (the sub-pixel jitter of
``render(jitter=True)``). The ``tracer`` command is ``tracer.cli``.
"""

from .camera import halton_jitter
from .render import Render, render, render_sequence
from .scenes import scene_names as scenes

__all__ = ["Render", "halton_jitter", "render", "render_sequence", "scenes"]
