"""Edge-stopping factors of the cross filter, each a log-weight L(p, q) <= 0 with L(p, p) = 0.

A factor has two halves:
  ``prepare(params, guides) -> (coefs, pf, qf)`` runs once per weighted sum: it turns the
  user's parameters (scalar or (H, W)) and guide planes (C, H, W) into coefficients and
  features (so that each tap costs no division by a sigma and no repeated work);
  ``logw(coefs, pf, fp, fq, tap) -> (H, W)`` runs once per tap, from features at p (``fp``,
  ``pf``) and at q = p + (tap.dy, tap.dx) (``fq``).

A factor that compares one q-feature (``Factor.feature``) applies to any other feature as
the term ``"name@feature"`` (``factor_of``): e.g. ``("color@normal", "color@depth")`` are two
squared-distance Gaussians on two guides, each with its own coefficients
(``coefs["color@normal"]``), for callers that build their features themselves.

Gaussians are exp(-d^2 / (2 sigma^2)) throughout; a sigma -> 0 gives weight 0 to every q != p
with d > 0 (the identity) and sigma -> inf gives weight 1 (the factor disappears).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..color import luminance
from ..xla import sum_slices

VAR_EPS = 1e-10    # Rousselle et al. 2012's epsilon in the variance-normalised distance
SVGF_L_EPS = 1e-10  # Schied et al. 2017: sigma_l sqrt(g(Var)) + eps
SVGF_Z_EPS = 1e-6   # Schied et al. 2017: sigma_z |grad z . (p - q)| + eps (scene units)
DOT_TINY = 1.8e-35  # smallest normal dot product kept, about e^-80 (a normal float32)


class FilterError(ValueError):
    """A filter call with a missing guide or parameter, or a shape that does not fit."""


class Factor(NamedTuple):
    params: tuple[str, ...]   # parameter names it reads
    guides: tuple[str, ...]   # guide names it reads
    prepare: Callable
    logw: Callable
    doc: str
    feature: str | None = None     # the one q-feature it compares ("name@other" replaces it)
    check: Callable | None = None  # (taps, pf) -> None, raises FilterError on misfit inputs


def tap_channels(taps) -> dict[tuple[int, int], int]:
    """(dy, dx) -> channel of per-tap planes (the tap logits): the rank of the offset among the
    stencil's offsets, the taps and the centre, in (dy, dx) order (row-major for a square
    stencil). The C++ kernels number the taps the same way."""
    offsets = sorted({(t.dy, t.dx) for t in taps} | {(0, 0)})
    return {o: i for i, o in enumerate(offsets)}


def _half_inv_sq(sigma):
    return 0.5 / (sigma * sigma)


@jax.custom_jvp
def chsum(a):
    """Sum over the leading (channel) axis as plane additions (``xla.sum_slices``), with a
    reduce's derivative (below)."""
    return sum_slices(a, 0)


@chsum.defjvp
def _chsum_jvp(primals, tangents):
    # As a reduce, whose transpose is a broadcast over channels; the plane additions transpose
    # to one zero-padded (C, H, W) array per channel, summed.
    return chsum(primals[0]), jnp.sum(tangents[0], axis=0)


def _sqdist(a, b):
    d = a - b
    return chsum(d * d)


def gauss3x3(v):
    """3x3 binomial blur [1, 2, 1] x [1, 2, 1] / 16 with edge clamping, (C, H, W) -> (C, H, W).

    Schied et al. 2017 (SVGF), Sec. 4.4: the variance driving the luminance edge-stopping
    function is prefiltered with a 3x3 Gaussian to make it robust.
    """
    p = jnp.pad(v, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = v.shape[-2:]
    rows = 0.25 * p[:, :, 0:w] + 0.5 * p[:, :, 1:w + 1] + 0.25 * p[:, :, 2:w + 2]
    return 0.25 * rows[:, 0:h] + 0.5 * rows[:, 1:h + 1] + 0.25 * rows[:, 2:h + 2]


def depth_gradient(z):
    """(1, H, W) depth -> (2, H, W) [dz/dy, dz/dx] in units per pixel, robust at silhouettes.

    Of the forward and backward differences the one of smaller magnitude is kept, so a pixel on
    a silhouette takes the slope of its own surface rather than the jump to the background.
    """
    def along(axis):
        # Odd reflection continues the first and last differences past the border, so both
        # one-sided differences exist everywhere (and are equal there); one fused pass.
        pads = [(0, 0)] * z.ndim
        pads[axis] = (1, 1)
        zp = jnp.pad(z, pads, mode="reflect", reflect_type="odd")
        n = z.shape[axis]
        fwd = lax.slice_in_dim(zp, 2, n + 2, axis=axis) - z
        bwd = z - lax.slice_in_dim(zp, 0, n, axis=axis)
        return jnp.where(jnp.abs(fwd) < jnp.abs(bwd), fwd, bwd)

    return jnp.concatenate([along(1), along(2)])


# --- spatial -----------------------------------------------------------------------------------

def _spatial_prepare(p, g):
    return (_half_inv_sq(p["sigma_s"]),), {}, {}


def _spatial_logw(c, pf, fp, fq, tap):
    """exp(-|o|^2 / (2 sigma_s^2)): the spatial Gaussian (Tomasi & Manduchi 1998)."""
    return -c[0] * (tap.dy * tap.dy + tap.dx * tap.dx)


# --- colour, three forms -------------------------------------------------------------------------

def _color_prepare(p, g):
    return (_half_inv_sq(p["sigma_color"]),), {}, {"color": g["color"]}


def _color_logw(c, pf, fp, fq, tap):
    """exp(-|I_p - I_q|^2 / (2 sigma_color^2)), |.| the Euclidean norm over channels."""
    return -c[0] * _sqdist(fp["color"], fq["color"])


def _color_var_uniform_prepare(p, g):
    two_s2 = 2.0 * p["noise_std"] * p["noise_std"]
    return (two_s2, 1.0 / (VAR_EPS + p["color_k"] ** 2 * two_s2)), {}, {"color": g["color"]}


def _color_var_uniform_logw(c, pf, fp, fq, tap):
    """Rousselle et al. 2012, eq. 5 with uniform variance s^2 (noise_std = s, k = color_k):
    d^2 = max(0, dI^2 - 2 s^2) / (eps + k^2 2 s^2), weight exp(-d^2); dI^2 is the mean over
    channels of the squared difference."""
    n = fp["color"].shape[0]
    return -jnp.maximum(0.0, _sqdist(fp["color"], fq["color"]) / n - c[0]) * c[1]


def _color_var_prepare(p, g):
    return (p["color_k"] ** 2,), {}, {"color": g["color"], "variance": g["variance"]}


def _color_var_logw(c, pf, fp, fq, tap):
    """Rousselle et al. 2012, eq. 5 with per-pixel variance:
    d^2 = max(0, dI^2 - (Var_p + min(Var_p, Var_q))) / (eps + k^2 (Var_p + Var_q)),
    weight exp(-d^2); dI^2 the mean over channels of the squared difference."""
    n = fp["color"].shape[0]
    vp, vq = fp["variance"][0], fq["variance"][0]
    num = jnp.maximum(0.0, _sqdist(fp["color"], fq["color"]) / n - (vp + jnp.minimum(vp, vq)))
    return -num / (VAR_EPS + c[0] * (vp + vq))


def _luminance_svgf_prepare(p, g):
    sd = jnp.sqrt(gauss3x3(g["variance"])[0] + VAR_EPS)
    return (1.0 / (p["sigma_l"] * sd + SVGF_L_EPS),), {}, {"luminance": luminance(g["color"], axis=0, keepdims=True)}


def _luminance_svgf_logw(c, pf, fp, fq, tap):
    """Schied et al. 2017 (SVGF), eq. 3: exp(-|l_p - l_q| / (sigma_l sqrt(g3x3(Var(l_p))) + eps))."""
    return -jnp.abs(fp["luminance"][0] - fq["luminance"][0]) * c[0]


# --- geometry ----------------------------------------------------------------------------------

def _normal_prepare(p, g):
    return (p["sigma_n"],), {}, {"normal": g["normal"]}


def _normal_logw(c, pf, fp, fq, tap):
    """max(0, n_p . n_q)^sigma_n (SVGF eq. 4), in log space: sigma_n log(clip(n_p . n_q)).

    The dot product is clipped to [e^-80, 1] so the log and its gradient stay finite (zero
    normals, which mark misses, give weight ~0 for sigma_n >= 1; sigma_n = 0 gives weight 1).
    Below the clip the log's argument is a constant, not the clipped dot: otherwise the
    gradient there is 0 x sigma_n / e^-80, which overflows float32 (a NaN) once the cotangent
    exceeds about 1e3 / sigma_n (HDR colours)."""
    dot = chsum(fp["normal"] * fq["normal"])
    kept = dot > DOT_TINY
    return c[0] * jnp.where(kept, jnp.log(jnp.minimum(jnp.where(kept, dot, 1.0), 1.0)),
                            math.log(DOT_TINY))


def _depth_prepare(p, g):
    z = g["depth"]
    zp = jnp.maximum(jnp.abs(z[0]), 1e-6)
    return (_half_inv_sq(p["sigma_depth"] * zp),), {"depth_grad": depth_gradient(z)}, {"depth": z}


def _depth_logw(c, pf, fp, fq, tap):
    """Gaussian of the distance of z_q from the plane through p with slopes dz/dy, dz/dx,
    relative to z_p: exp(-((z_q - z_p - dy dz/dy - dx dz/dx) / z_p)^2 / (2 sigma_depth^2))
    (the planar-surface depth test of the joint bilateral lecture; relative so that
    sigma_depth does not depend on the scene's units)."""
    gy, gx = pf["depth_grad"][0], pf["depth_grad"][1]
    d = fq["depth"][0] - fp["depth"][0] - tap.dy * gy - tap.dx * gx
    return -c[0] * d * d


def _depth_svgf_prepare(p, g):
    z = g["depth"]
    return (p["sigma_z"],), {"depth_grad": depth_gradient(z)}, {"depth": z}


def _depth_svgf_logw(c, pf, fp, fq, tap):
    """Schied et al. 2017 (SVGF), eq. 2: exp(-|z_p - z_q| / (sigma_z |grad z(p) . (p - q)| + eps))."""
    gy, gx = pf["depth_grad"][0], pf["depth_grad"][1]
    scale = c[0] * jnp.abs(tap.dy * gy + tap.dx * gx) + SVGF_Z_EPS
    return -jnp.abs(fp["depth"][0] - fq["depth"][0]) / scale


# --- material ------------------------------------------------------------------------------------

def _albedo_prepare(p, g):
    return (_half_inv_sq(p["sigma_albedo"]),), {}, {"albedo": g["albedo"]}


def _albedo_logw(c, pf, fp, fq, tap):
    """exp(-|a_p - a_q|^2 / (2 sigma_albedo^2))."""
    return -c[0] * _sqdist(fp["albedo"], fq["albedo"])


def _roughness_prepare(p, g):
    return (_half_inv_sq(p["sigma_roughness"]),), {}, {"roughness": g["roughness"]}


def _roughness_logw(c, pf, fp, fq, tap):
    """exp(-(r_p - r_q)^2 / (2 sigma_roughness^2))."""
    return -c[0] * _sqdist(fp["roughness"], fq["roughness"])


def objectid_planes(ids):
    """(1, H, W) uint32 ids -> (2, H, W) float planes (high and low 16 bits), exact in float32."""
    ids = jnp.asarray(ids).astype(jnp.uint32)
    return jnp.concatenate([(ids >> 16).astype(jnp.float32), (ids & 0xFFFF).astype(jnp.float32)])


def _objectid_prepare(p, g):
    return (), {}, {"objectid": g["objectid"]}


def _objectid_logw(c, pf, fp, fq, tap):
    """Hard object-id test: weight 1 for the same id, 0 otherwise."""
    same = (fp["objectid"][0] == fq["objectid"][0]) & (fp["objectid"][1] == fq["objectid"][1])
    return jnp.where(same, 0.0, -jnp.inf)


# --- predicted kernels ---------------------------------------------------------------------------

def _tap_logits_prepare(p, g):
    return (), {"tap_logits": g["tap_logits"]}, {}


def _tap_logits_logw(c, pf, fp, fq, tap):
    """Bako et al. 2017 (KPCN), eq. 5: a softmax of per-pixel logits z over the taps, in log
    space relative to the centre, z_t(p) - z_centre(p) (the mechanism normalises). z is a
    (K, H, W) p-only plane, channel t the tap's (``tap_channels``), the centre the middle one."""
    z, i = pf["tap_logits"], tap.index
    zi = z[i] if isinstance(i, int) else lax.dynamic_index_in_dim(z, i, 0, keepdims=False)
    return zi - z[z.shape[0] // 2]


def _tap_logits_check(taps, pf):
    channels = tap_channels(taps)
    k = len(channels)
    z = pf.get("tap_logits")
    if z is None or z.ndim != 3 or z.shape[0] != k:
        raise FilterError(f"tap logits must be a ({k}, H, W) plane, one channel per offset of "
                          f"the stencil (the centre included), got "
                          f"{None if z is None else z.shape}")
    if channels[(0, 0)] != k // 2:
        raise FilterError("tap logits need the centre to be the stencil's middle offset in "
                          "(dy, dx) order (true of point-symmetric stencils)")


FACTORS: dict[str, Factor] = {
    "spatial": Factor(("sigma_s",), (), _spatial_prepare, _spatial_logw, _spatial_logw.__doc__),
    "color": Factor(("sigma_color",), ("color",), _color_prepare, _color_logw,
                    _color_logw.__doc__, "color"),
    "color_var_uniform": Factor(("color_k", "noise_std"), ("color",), _color_var_uniform_prepare,
                                _color_var_uniform_logw, _color_var_uniform_logw.__doc__, "color"),
    "color_var": Factor(("color_k",), ("color", "variance"), _color_var_prepare, _color_var_logw,
                        _color_var_logw.__doc__),
    "luminance_svgf": Factor(("sigma_l",), ("color", "variance"), _luminance_svgf_prepare,
                             _luminance_svgf_logw, _luminance_svgf_logw.__doc__, "luminance"),
    "normal": Factor(("sigma_n",), ("normal",), _normal_prepare, _normal_logw,
                     _normal_logw.__doc__, "normal"),
    "depth": Factor(("sigma_depth",), ("depth",), _depth_prepare, _depth_logw,
                    _depth_logw.__doc__),
    "depth_svgf": Factor(("sigma_z",), ("depth",), _depth_svgf_prepare, _depth_svgf_logw,
                         _depth_svgf_logw.__doc__),
    "albedo": Factor(("sigma_albedo",), ("albedo",), _albedo_prepare, _albedo_logw,
                     _albedo_logw.__doc__, "albedo"),
    "roughness": Factor(("sigma_roughness",), ("roughness",), _roughness_prepare,
                        _roughness_logw, _roughness_logw.__doc__, "roughness"),
    "objectid": Factor((), ("objectid",), _objectid_prepare, _objectid_logw,
                       _objectid_logw.__doc__),
    "tap_logits": Factor((), ("tap_logits",), _tap_logits_prepare, _tap_logits_logw,
                         _tap_logits_logw.__doc__, check=_tap_logits_check),
}


def factor_of(name: str) -> tuple[Factor, str | None]:
    """The factor of a log-weight term and the feature it compares instead of its own: "color"
    is ``FACTORS["color"]`` (None: its own feature), "color@normal" the same formula on the
    feature "normal" (factors with a ``feature`` only)."""
    base, at, feature = name.partition("@")
    if base not in FACTORS:
        raise FilterError(f"unknown factor {base!r}; known: {sorted(FACTORS)}")
    fac = FACTORS[base]
    if at and (fac.feature is None or not feature):
        raise FilterError(f"factor term {name!r}: only factors that compare one feature apply "
                          f"to another ({sorted(n for n, f in FACTORS.items() if f.feature)})")
    return fac, (feature or None)


class LogWeight(NamedTuple):
    """The summed log-weight of a fixed tuple of factors: hashable, so usable in a static Plan."""

    factors: tuple[str, ...]  # names in FACTORS, or "name@feature" terms (``factor_of``)

    def __call__(self, tap, coefs, pf, fp, fq):
        total = tap.logw
        for name in self.factors:
            fac, feature = factor_of(name)
            p, q = (fp, fq) if feature is None else (
                {fac.feature: fp[feature]}, {fac.feature: fq[feature]})
            total = total + fac.logw(coefs[name], pf, p, q, tap)
        return total

    def check(self, taps, pf, qf):
        """Raise FilterError when a term is unknown, the feature a "name@feature" term reads
        is not given, or a factor's inputs do not fit the stencil."""
        for name in self.factors:
            fac, feature = factor_of(name)
            if feature is not None and feature not in qf:
                raise FilterError(f"factor term {name!r} reads the feature {feature!r}, which "
                                  f"is not given; given: {sorted(qf)}")
            if fac.check is not None:
                fac.check(taps, pf)
