"""tracer: a wavefront CPU path tracer on embreex (Embree 4), numpy only.

Python API: ``render(scene, spp=, width=, height=, ...) -> Render``, ``render_sequence``,
``scenes()`` (name -> one-line description), ``halton_jitter(frame)`` (the sub-pixel jitter of
``render(jitter=True)``), ``Pipelines(scene)`` (render pipelines forked once, for many renders
of one scene: ``render(..., pool=)``). The ``tracer`` command is ``tracer.cli``.
"""

from .camera import halton_jitter
from .pipelines import Pipelines
from .render import Render, render, render_sequence
from .scenes import scene_names as scenes

__all__ = ["Pipelines", "Render", "halton_jitter", "render", "render_sequence", "scenes"]
