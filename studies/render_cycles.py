"""Render a scene of ``studies.xr_scenes`` with Blender Cycles, headless (``pip install
--no-deps bpy``: bpy 5.0.1 asks for numpy 1.26, which jax cannot import; it renders with
numpy 2).

    python -m studies.render_cycles SCENE OUT.exr --spp 4 --size 192 --seed 0

What a Cycles user gets for denoising: CPU, box pixel filter, adaptive sampling and the
denoiser off, the view layer's *Denoising Data* passes on (``denoising_store_passes``), saved by
the render itself as a multilayer EXR. Blender 5 writes it as a multi-part file, one part per
pass: ``ViewLayer.Combined.R/G/B/A``, ``ViewLayer.Denoising Albedo.R/G/B``,
``ViewLayer.Denoising Normal.X/Y/Z`` (camera space) and ``ViewLayer.Denoising Depth.Z``; no
variance. Cycles' biasing defaults (indirect clamp 10, filter glossy 1) are switched off so that
a reference is the converged image of the same estimator; its default sampling pattern stays.
The geometry is turned from the scenes' y-up world to Blender's z-up one: (x, y, z) ->
(x, -z, y).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

from studies import xr_procedural, xr_scenes

MAX_BOUNCES = 8


def z_up(p) -> np.ndarray:
    """Y-up world coordinates (..., 3) to Blender's z-up ones."""
    p = np.asarray(p, np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def material(bpy, spec, assets, name):
    """A Cycles material of a material spec of ``xr_scenes``."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    kind = spec["type"]
    if kind == "diffuse":
        shader = nodes.new("ShaderNodeBsdfDiffuse")
        if spec["texture"]:
            tex = nodes.new("ShaderNodeTexImage")
            tex.image = bpy.data.images.load(str(assets[spec["texture"]]))
            links.new(tex.outputs["Color"], shader.inputs["Color"])
        else:
            shader.inputs["Color"].default_value = (*spec["rgb"], 1.0)
    elif kind == "glass":
        shader = nodes.new("ShaderNodeBsdfGlass")
        shader.inputs["IOR"].default_value = spec["ior"]
        shader.inputs["Roughness"].default_value = 0.0
    elif kind == "metal":
        shader = nodes.new("ShaderNodeBsdfPrincipled")
        shader.inputs["Base Color"].default_value = (*spec["rgb"], 1.0)
        shader.inputs["Metallic"].default_value = 1.0
        shader.inputs["Roughness"].default_value = math.sqrt(spec["alpha"])  # alpha = r^2
    elif kind == "light":
        shader = nodes.new("ShaderNodeEmission")
        shader.inputs["Color"].default_value = (*spec["radiance"], 1.0)
        shader.inputs["Strength"].default_value = 1.0
    else:
        raise ValueError(f"unknown material type {kind!r}")
    links.new(shader.outputs[0], out.inputs["Surface"])
    return mat


def add_mesh(bpy, mesh, mat):
    """A Blender object of an ``xr_scenes.Mesh`` (uvs per loop; smooth shading if asked)."""
    me = bpy.data.meshes.new(mesh.name)
    me.from_pydata(z_up(mesh.positions).tolist(), [], mesh.faces.tolist())
    uv = me.uv_layers.new(name="UVMap")
    uv.data.foreach_set("uv", mesh.uvs[mesh.faces.ravel()].astype(np.float32).ravel().tolist())
    if mesh.smooth:
        me.shade_smooth()
    me.materials.append(mat)
    me.update()
    obj = bpy.data.objects.new(mesh.name, me)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def build(bpy, sc, size: int, assets) -> None:
    """Fill Blender's (empty) current scene with ``sc``: meshes, camera, world."""
    from mathutils import Vector

    scene = bpy.context.scene
    for mesh in sc.meshes:
        add_mesh(bpy, mesh, material(bpy, mesh.material, assets, mesh.name))
    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "VERTICAL"
    cam_data.angle_y = math.radians(sc.fov)
    cam = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam)
    origin, target = Vector(z_up(sc.origin).tolist()), Vector(z_up(sc.target).tolist())
    cam.location = origin
    cam.rotation_euler = (target - origin).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    background = world.node_tree.nodes["Background"]
    if sc.env:
        name, scale = sc.env
        env = world.node_tree.nodes.new("ShaderNodeTexEnvironment")
        env.image = bpy.data.images.load(str(assets[name]))
        world.node_tree.links.new(env.outputs["Color"], background.inputs["Color"])
        background.inputs["Strength"].default_value = scale
    else:
        background.inputs["Color"].default_value = (0, 0, 0, 1)
    scene.world = world
    scene.render.resolution_x = scene.render.resolution_y = size
    scene.render.resolution_percentage = 100


def settings(bpy, spp: int, seed: int) -> None:
    """Cycles and output settings (see the module docstring)."""
    scene = bpy.context.scene
    scene.render.engine = "CYCLES"
    c = scene.cycles
    c.device = "CPU"
    c.samples = spp
    c.seed = seed
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.pixel_filter_type = "BOX"
    c.max_bounces = c.diffuse_bounces = c.glossy_bounces = MAX_BOUNCES
    c.transmission_bounces = c.transparent_max_bounces = MAX_BOUNCES
    c.sample_clamp_indirect = 0.0
    c.blur_glossy = 0.0
    scene.view_layers[0].cycles.denoising_store_passes = True
    image = scene.render.image_settings
    image.media_type = "MULTI_LAYER_IMAGE"
    image.file_format = "OPEN_EXR_MULTILAYER"
    image.color_depth = "32"
    image.exr_codec = "ZIP"


def render(scene_name: str, out, *, spp: int, size: int, seed: int, assets_dir) -> None:
    """Render ``scene_name`` into the multilayer EXR ``out``."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    assets = xr_scenes.asset_paths(assets_dir)
    build(bpy, xr_procedural.lookup(scene_name), size, assets)
    settings(bpy, spp, seed)
    bpy.context.scene.render.filepath = str(Path(out).resolve())
    bpy.ops.render.render(write_still=True)
    if not Path(out).is_file():
        raise RuntimeError(f"Blender did not write {out}")


def main(argv=None):
    a = xr_procedural.render_parser(__doc__.split("\n\n")[0]).parse_args(argv)
    render(a.scene, a.out, spp=a.spp, size=a.size, seed=a.seed,
           assets_dir=xr_procedural.assets_dir(a))


if __name__ == "__main__":
    sys.exit(main())
