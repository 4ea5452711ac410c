"""skydrop for Python: the Rust envs of `skydrop train` / `skydrop eval` as Gymnasium
environments (``import skydrop.gym``), and :func:`export` to fly a Python-trained actor with
``skydrop eval`` and ``skydrop fly``."""

from ._skydrop import Env, VecEnv, export_actor  # noqa: F401
from .export import export  # noqa: F401

__all__ = ["Env", "VecEnv", "export", "export_actor"]
