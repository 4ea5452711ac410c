"""Writing a Python-trained actor as a skydrop model: safetensors + model card that
``skydrop eval --model`` and ``skydrop fly --model`` load.

The layout is skydrop's own actor: a stack of linear layers, ``tanh`` after every one
(the last too: the action is the normalised N_z in [-1, 1]), the first taking the
observation of the card's ``obs_spec``, the last giving 1 value.
"""

import json

import numpy as np

from . import _skydrop


def _layers_of(actor):
    """(weights, biases) from a list of (W [out, in], b [out]) pairs or a torch module made of
    ``Linear`` and ``Tanh`` layers (e.g. Stable-Baselines3's TD3 actor with
    ``activation_fn=nn.Tanh``: ``model.policy.actor.mu``)."""
    if isinstance(actor, (list, tuple)):
        pairs = list(actor)
    else:
        modules = list(actor.modules()) if hasattr(actor, "modules") else []
        linear = [m for m in modules if type(m).__name__ == "Linear"]
        acts = [type(m).__name__ for m in modules if type(m).__name__ in ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU")]
        if not linear:
            raise ValueError("no Linear layers found: give [(W, b), ...] or a torch module of Linear + Tanh")
        if any(a != "Tanh" for a in acts) or len(acts) != len(linear):
            raise ValueError(
                f"skydrop actors are Linear + Tanh after every layer; this module has activations {acts} "
                f"for {len(linear)} Linear layers (train with activation_fn=nn.Tanh and a tanh output)"
            )
        pairs = [(m.weight.detach().cpu().numpy(), m.bias.detach().cpu().numpy()) for m in linear]
    weights = [np.ascontiguousarray(np.asarray(w, dtype=np.float32)) for w, _ in pairs]
    biases = [np.ascontiguousarray(np.asarray(b, dtype=np.float32).reshape(-1)) for _, b in pairs]
    for i, w in enumerate(weights):
        if w.ndim != 2:
            raise ValueError(f"layer {i}: weight of shape {w.shape}, expected [out, in]")
    return weights, biases


def export(actor, path, *, preset, task, obs_spec=None, reward=None, training=None):
    """Writes ``actor`` to ``path`` (``.safetensors``) and its card (``path`` with ``.json``);
    returns the card's path. The files are loaded back as ``skydrop eval`` loads them before
    this returns, so a mismatch (layer sizes, obs spec) is an error here, not at flight time.

    ``obs_spec`` defaults to the task's (``eq10`` guidance, ``eq11`` aiming); ``training`` is a
    dict recorded in the card (how it was trained: library, algorithm, seed, steps, ...).
    """
    if obs_spec is None:
        obs_spec = "eq10" if task == "guidance" else "eq11"
    weights, biases = _layers_of(actor)
    return _skydrop.export_actor(
        str(path),
        preset,
        task,
        obs_spec,
        weights,
        biases,
        reward,
        json.dumps(training) if training is not None else None,
    )
