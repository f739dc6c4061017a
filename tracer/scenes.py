"""The built-in procedural scenes (no downloads) and their camera paths.

``cornell`` reproduces Mitsuba 3's ``mitsuba.cornell_box()`` (same transforms, reflectances,
light radiance, camera and field of view; only its Gaussian film filter is replaced by the box
filter), so that both renderers converge to the same image. Frame 0 of every camera path is the
scene's still camera.
"""

from __future__ import annotations

import functools

import numpy as np

from .camera import Camera
from .scene import Material, Scene, SceneBuilder, cube, rectangle, rotate, scale, translate

WHITE = Material((0.885809, 0.698859, 0.666422))
GREEN = Material((0.105421, 0.37798, 0.076425))
RED = Material((0.570068, 0.0430135, 0.0443706))
CORNELL_LIGHT = (18.387, 13.9873, 6.75357)


def _sway(frame: int, origin, target, amplitude: float, period: int = 48) -> Camera:
    """A camera path: the origin swings sideways by ``amplitude`` with the given period."""
    dx = amplitude * np.sin(2 * np.pi * frame / period)
    return Camera((origin[0] + dx, origin[1], origin[2]), target)


def cornell() -> Scene:
    b = SceneBuilder()
    b.add("floor", rectangle(translate(0, -1, 0) @ rotate((1, 0, 0), -90)), WHITE)
    b.add("ceiling", rectangle(translate(0, 1, 0) @ rotate((1, 0, 0), 90)), WHITE)
    b.add("back", rectangle(translate(0, 0, -1)), WHITE)
    b.add("green-wall", rectangle(translate(1, 0, 0) @ rotate((0, 1, 0), -90)), GREEN)
    b.add("red-wall", rectangle(translate(-1, 0, 0) @ rotate((0, 1, 0), 90)), RED)
    b.add("small-box", cube(translate(0.335, -0.7, 0.38) @ rotate((0, 1, 0), -17) @ scale(0.3)),
          WHITE)
    b.add("large-box", cube(translate(-0.33, -0.4, -0.28) @ rotate((0, 1, 0), 18.25)
                            @ scale(0.3, 0.61, 0.3)), WHITE)
    b.add("light", rectangle(translate(0, 0.99, 0.01) @ rotate((1, 0, 0), 90)
                             @ scale(0.23, 0.19, 0.19)), WHITE, emission=CORNELL_LIGHT)
    path = functools.partial(_sway, origin=(0.0, 0.0, 3.9), target=(0.0, 0.0, 0.0), amplitude=0.3)
    return b.build("cornell", path, "Mitsuba 3's Cornell box (diffuse, one area light)")


_SCENES = {"cornell": cornell}


def scene_names() -> dict[str, str]:
    """name -> one-line description of every built-in scene."""
    return {name: get_scene(name).description for name in _SCENES}


@functools.lru_cache(maxsize=None)
def get_scene(name: str) -> Scene:
    """The built-in scene ``name`` (built once per process); unknown names list the known ones."""
    if name not in _SCENES:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(_SCENES)}")
    return _SCENES[name]()
