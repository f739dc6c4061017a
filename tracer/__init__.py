"""tracer: a wavefront CPU path tracer on embreex (Embree 4), numpy only.

Python API: ``render(scene, spp=, width=, height=, ...) -> Render`` (numpy buffers, header,
timings; ``Render.write(path)`` writes the EXR), ``render_cached(scene, cache_dir=, ...)`` (the
same, rendered once into an EXR cache keyed by every option and the tracer's code),
``render_sequence``, ``scenes()`` (name -> one-line description), ``halton_jitter(frame)``
(the sub-pixel jitter of ``render(jitter=True)``), ``Pipelines(scene)`` (render pipelines
forked once, for many renders of one scene: ``render(..., pool=)``). EXR files:
``tracer.exr``; per-sample output (``render(..., samples=True)``) and its EXR layout:
``tracer.samples``. The ``tracer`` command is ``tracer.cli``. The tracer imports neither JAX nor
jaxdenoise; ``jaxdenoise.frame.frame_from_render(r)`` makes a Render a jaxdenoise Frame.
"""

from .cache import render_cached
from .camera import halton_jitter
from .pipelines import Pipelines
from .render import Render, render, render_sequence
from .scenes import scene_names as scenes

__all__ = ["Pipelines", "Render", "halton_jitter", "render", "render_cached", "render_sequence",
           "scenes"]
