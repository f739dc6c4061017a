"""The layer-embedding denoiser (Munkberg and Hasselgren 2020): ``model`` (the denoiser),
``data`` (per-sample training renders), ``train`` (the training loop)."""

from .model import *  # noqa: F401,F403
from .model import __all__  # noqa: F401
