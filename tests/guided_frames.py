"""A small synthetic Frame with every guide, shared by the tests of the denoisers and of the
demodulation pipeline: random normals and albedo (a band of zero albedo: emitters and misses),
direct and indirect light and their variances."""

import numpy as np

from jaxdenoise.frame import Frame


def guided_frame(h=16, w=12, seed=0):
    rng = np.random.default_rng(seed)
    f32 = lambda a: np.asarray(a, np.float32)
    n = rng.normal(size=(h, w, 3)) * 0.3 + [0, 0, 1]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = rng.random((h, w, 3))
    albedo[:3] = 0.0  # an emitter / miss band: no albedo
    direct, indirect = rng.random((h, w, 3)), 0.5 * rng.random((h, w, 3))
    var = lambda: f32(0.01 * rng.random((h, w, 1)))
    return Frame(color=f32(direct + indirect), albedo=f32(albedo), normal=f32(n),
                 depth=f32(2 + rng.random((h, w, 1))), variance=var(), direct=f32(direct),
                 indirect=f32(indirect), direct_variance=var(), indirect_variance=var())
