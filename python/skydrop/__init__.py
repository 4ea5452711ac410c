"""skydrop for Python: the Rust envs of `skydrop train` / `skydrop eval` as Gymnasium
environments (``import skydrop.gym``), :func:`export` to fly a Python-trained actor with ``skydrop eval``
and ``skydrop fly``, and :class:`Policy` to run a skydrop model (e.g. a shipped one) from
Python: ``Policy("models/small-guidance.safetensors")(obs) -> action``; :func:`payload_fall`,
the SITL's ballistic model, judges a release from ``result.json``'s release state."""

from ._skydrop import Env, Policy, VecEnv, export_actor, payload_fall  # noqa: F401
from .export import export  # noqa: F401

__all__ = ["Env", "Policy", "VecEnv", "export", "export_actor", "payload_fall"]
