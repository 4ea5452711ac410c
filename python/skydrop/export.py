"""Writing a Python-trained actor as a skydrop model: safetensors + model card that
``skydrop eval --model`` and ``skydrop fly --model`` load.

The layout is a stack of linear layers, the first taking the observation of the card's
``obs_spec``, the last giving 1 value through ``tanh`` (the normalised N_z in [-1, 1]), with
``tanh`` (skydrop's own actors) or ``relu`` (Stable-Baselines3's) between them.
"""

import json

import numpy as np

from . import _skydrop


_ACTS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid")


def _layers_of(actor):
    """(weights, biases, activation) from a list of (W [out, in], b [out]) pairs (tanh after
    every layer) or a torch module of ``Linear`` layers with ``Tanh`` or ``ReLU`` between them
    and a ``Tanh`` at the end, e.g. Stable-Baselines3 TD3's ``model.policy.actor.mu``."""
    if isinstance(actor, (list, tuple)):
        pairs, activation = list(actor), "tanh"
    else:
        modules = list(actor.modules()) if hasattr(actor, "modules") else []
        linear = [m for m in modules if type(m).__name__ == "Linear"]
        acts = [type(m).__name__ for m in modules if type(m).__name__ in _ACTS]
        if not linear:
            raise ValueError("no Linear layers found: give [(W, b), ...] or a torch module of Linear layers")
        hidden = set(acts[:-1])
        if len(acts) != len(linear) or acts[-1:] != ["Tanh"] or len(hidden) > 1 or not hidden <= {"Tanh", "ReLU"}:
            raise ValueError(
                f"skydrop flies Linear layers with Tanh or ReLU between them and a Tanh output; this "
                f"module has activations {acts} for {len(linear)} Linear layers"
            )
        activation = "relu" if hidden == {"ReLU"} else "tanh"
        pairs = [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in linear]
    weights = [np.ascontiguousarray(np.asarray(w, dtype=np.float32)) for w, _ in pairs]
    biases = [np.ascontiguousarray(np.asarray(b, dtype=np.float32).reshape(-1)) for _, b in pairs]
    for i, w in enumerate(weights):
        if w.ndim != 2:
            raise ValueError(f"layer {i}: weight of shape {w.shape}, expected [out, in]")
    return weights, biases, activation


def export(actor, path, *, preset, task, obs_spec=None, reward=None, training=None, activation=None):
    """Writes ``actor`` to ``path`` (``.safetensors``) and its card (``path`` with ``.json``);
    returns the card's path. The files are loaded back as ``skydrop eval`` loads them before
    this returns, so a mismatch (layer sizes, obs spec) is an error here, not at flight time.

    ``obs_spec`` defaults to the task's (``eq10`` guidance, ``eq11`` aiming); ``training`` is a
    dict recorded in the card (how it was trained: library, algorithm, seed, steps, ...).
    ``activation`` (``tanh`` or ``relu`` hidden layers; the output is tanh) overrides what a
    list of arrays implies (tanh) or a torch module shows.
    """
    if obs_spec is None:
        obs_spec = "eq10" if task == "guidance" else "eq11"
    weights, biases, found = _layers_of(actor)
    return _skydrop.export_actor(
        str(path),
        preset,
        task,
        obs_spec,
        weights,
        biases,
        reward,
        json.dumps(training) if training is not None else None,
        activation or found,
    )
