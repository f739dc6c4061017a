"""Render a scene of ``studies.xr_scenes`` with Mitsuba 3 (``pip install mitsuba``).

    python -m studies.render_mitsuba SCENE OUT.exr --spp 4 --size 192 --seed 0 [--reference]

What a Mitsuba user gets for denoising: the ``aov`` integrator around a ``path`` integrator
(max depth 8), box pixel filter, independent sampler, written by Mitsuba's own ``Bitmap`` as an
EXR with channels ``R,G,B,A``, ``albedo.R/G/B``, ``nn.X/Y/Z`` (``sh_normal``, world space) and
``dd.Y`` (``depth``, distance along the camera ray). Noisy renders also carry ``variance.Y``:
the variance of the pixel mean of luminance (Rec. 709), from the samples themselves. It is
rendered as ``spp`` passes of one sample per pixel (with a box filter a pixel of a one-sample
pass *is* that sample), so the sample variance of luminance is exact; Mitsuba's ``moment``
integrator would give only per-channel moments. At 1 spp the variance is 0, as in the tracer.
A ``--reference`` render has no variance and is made of passes of up to 64 spp (bounded
memory).
Meshes are written as PLY files into the asset folder (made by ``xr_scenes.write_assets``).
"""

from __future__ import annotations

import math
import struct
import sys
from pathlib import Path

import numpy as np

from studies import xr_procedural, xr_scenes

# Dr.Jit's LLVM backend needs LLVM 16 or newer (Debian 12's default LLVM 14/15 abort on
# ``fminimum``; ``apt-get install libllvm19``); without it the scalar variant renders (slower).
LLVM = Path("/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
AOVS = "albedo:albedo,nn:sh_normal,dd.y:depth"
MAX_DEPTH = 8
LUMA = np.array([0.2126, 0.7152, 0.0722])


def write_ply(path, mesh) -> None:
    """A binary little-endian PLY of ``mesh`` (positions, normals, uvs, triangles)."""
    n, m = len(mesh.positions), len(mesh.faces)
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
            "property float x\nproperty float y\nproperty float z\n"
            "property float nx\nproperty float ny\nproperty float nz\n"
            "property float u\nproperty float v\n"
            f"element face {m}\nproperty list uchar int vertex_indices\nend_header\n")
    verts = np.concatenate([mesh.positions, mesh.normals, mesh.uvs], 1).astype("<f4")
    faces = np.concatenate([np.full((m, 1), 3, np.int32), mesh.faces.astype(np.int32)], 1)
    face_bytes = b"".join(struct.pack("<B3i", *f) for f in faces)
    Path(path).write_bytes(head.encode() + verts.tobytes() + face_bytes)


def bsdf(material, assets) -> dict:
    """The Mitsuba BSDF dict of a material of ``xr_scenes`` (two-sided where it is opaque)."""
    kind = material["type"]
    if kind == "diffuse":
        if material["texture"]:
            refl = {"type": "bitmap", "filename": str(assets[material["texture"]])}
        else:
            refl = {"type": "rgb", "value": list(material["rgb"])}
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": refl}}
    if kind == "glass":
        return {"type": "dielectric", "int_ior": material["ior"], "ext_ior": 1.0}
    if kind == "metal":
        inner = ({"type": "conductor", "material": material["preset"]} if material["alpha"] == 0
                 else {"type": "roughconductor", "material": material["preset"],
                       "distribution": "ggx", "alpha": material["alpha"]})
        return {"type": "twosided", "bsdf": inner}
    if kind == "light":
        return {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.0, 0.0, 0.0]}}
    raise ValueError(f"unknown material type {kind!r}")


def scene_dict(sc, size: int, assets, mesh_dir) -> dict:
    """The Mitsuba scene dict of ``sc`` at size x size (camera, meshes, environment)."""
    import mitsuba as mi

    d = {"type": "scene",
         "integrator": {"type": "aov", "aovs": AOVS,
                        "image": {"type": "path", "max_depth": MAX_DEPTH}},
         "sensor": {"type": "perspective", "fov": sc.fov, "fov_axis": "y",
                    "to_world": mi.ScalarTransform4f().look_at(origin=list(sc.origin),
                                                               target=list(sc.target),
                                                               up=list(sc.up)),
                    "sampler": {"type": "independent", "sample_count": 1},
                    "film": {"type": "hdrfilm", "width": size, "height": size,
                             "rfilter": {"type": "box"}, "pixel_format": "rgba"}}}
    for mesh in sc.meshes:
        path = Path(mesh_dir) / f"{sc.name}_{mesh.name}.ply"
        write_ply(path, mesh)
        shape = {"type": "ply", "filename": str(path), "bsdf": bsdf(mesh.material, assets),
                 "face_normals": not mesh.smooth}
        if mesh.material["type"] == "light":
            shape["emitter"] = {"type": "area",
                                "radiance": {"type": "rgb", "value": list(mesh.material["radiance"])}}
        d[mesh.name] = shape
    if sc.env:
        name, scale = sc.env
        d["env"] = {"type": "envmap", "filename": str(assets[name]), "scale": scale}
    return d


def render(scene_name: str, out, *, spp: int, size: int, seed: int, reference: bool,
           assets_dir) -> None:
    """Render ``scene_name`` into the EXR ``out`` (see the module docstring for the layout)."""
    import os

    if LLVM.exists():
        os.environ.setdefault("DRJIT_LIBLLVM_PATH", str(LLVM))
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb" if LLVM.exists() else "scalar_rgb")
    assets = xr_scenes.asset_paths(assets_dir)
    scene = mi.load_dict(scene_dict(xr_procedural.lookup(scene_name), size, assets, assets_dir))
    per_pass = math.gcd(spp, 64) if reference else 1
    passes = spp // per_pass
    total = sq_luma = None
    for k in range(passes):
        img = np.asarray(mi.render(scene, seed=seed * 100003 + k, spp=per_pass), np.float64)
        total = img if total is None else total + img
        if not reference:
            y = img[..., :3] @ LUMA
            sq_luma = y ** 2 if sq_luma is None else sq_luma + y ** 2
    mean = total / passes
    # the film's channels less the nested integrator's own copy (``image.*``), which
    # mi.render leaves out of its tensor
    names = [f.name for f in scene.sensors()[0].film().bitmap().struct_()
             if not f.name.startswith("image.")]
    if len(names) != mean.shape[-1]:
        raise RuntimeError(f"Mitsuba channel names {names} do not match {mean.shape[-1]} channels")
    if not reference:
        ymean = mean[..., :3] @ LUMA
        # sample variance of luminance (n - 1 denominator) over n, the variance of the mean
        var = (np.zeros_like(ymean) if passes == 1
               else np.maximum(sq_luma / passes - ymean ** 2, 0) / (passes - 1))
        mean = np.concatenate([mean, var[..., None]], -1)
        names.append("variance.Y")
    bmp = mi.Bitmap(np.ascontiguousarray(mean, np.float32),
                    pixel_format=mi.Bitmap.PixelFormat.MultiChannel, channel_names=names)
    bmp.write(str(out))


def main(argv=None):
    p = xr_procedural.render_parser(__doc__.split("\n\n")[0])
    p.add_argument("--reference", action="store_true", help="no variance, passes of 64 spp")
    a = p.parse_args(argv)
    render(a.scene, a.out, spp=a.spp, size=a.size, seed=a.seed, reference=a.reference,
           assets_dir=xr_procedural.assets_dir(a))


if __name__ == "__main__":
    sys.exit(main())
