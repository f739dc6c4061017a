"""The built-in scenes have what the studies need them for."""

import numpy as np

import tracer
from jaxdenoise.frame import frame_from_render, validate_frame
from tracer.scenes import get_scene


def test_every_scene_is_listed_and_renders_valid_frames(render_small):
    assert set(tracer.scenes()) >= {"cornell", "whiteroom", "thin"}
    for name in tracer.scenes():
        validate_frame(frame_from_render(render_small(name, spp=2, size=(12, 16))))


def test_whiteroom_has_many_small_lights_one_large_and_a_glossy_material(render_small):
    sc = get_scene("whiteroom")
    emissive = [i + 1 for i, n in enumerate(sc.object_names)
                if sc.emission[sc.object_id == i + 1].max() > 0]
    areas = {}
    for oid in emissive:
        t = sc.tris[sc.object_id == oid]
        areas[oid] = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()
    small = [a for a in areas.values() if a < 0.05]
    assert len(small) >= 64 and max(areas.values()) > 10 * max(small)
    assert sc.glossy.any()
    f = frame_from_render(render_small("whiteroom", spp=2, size=(24, 32)))
    assert 0 < f.roughness.min() < 1  # the glossy table is in view


def test_thin_has_thin_bars_and_a_checker_floor(render_small):
    sc = get_scene("thin")
    assert sc.checker.any()
    f = frame_from_render(render_small("thin", spp=2, size=(48, 64)))
    floor = f.objectid[..., 0] == 1 + sc.object_names.index("floor")
    colours = np.unique(np.round(f.albedo[floor][:, 0], 2))
    assert colours.min() < 0.2 and colours.max() > 0.7  # both checker colours seen
    pickets = np.isin(f.objectid[..., 0], [1 + i for i, n in enumerate(sc.object_names)
                                           if n.startswith("picket")])
    assert pickets.any() and pickets.mean() < 0.1  # visible, but thin
