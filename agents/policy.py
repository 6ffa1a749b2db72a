"""Shipped policies as plain arrays: :func:`export_policy` writes an ``.npz``, :class:`NumpyPolicy` runs it.

The file holds the deterministic actor of an SB3 ``MlpPolicy`` (``mlp_extractor.policy_net`` and
``action_net``: the mean action), the VecNormalize observation statistics and a JSON metadata
record (observation layout version, action mode, control period, residual flag and scale,
training config, package version). Every entry is a plain numeric / byte array, so
``np.load(path, allow_pickle=False)`` reads it and loading never unpickles anything.

Arrays: ``W0, b0, W1, b1, ...`` (hidden layers, ``W`` of shape (out, in) as torch stores it),
``W_out, b_out`` (action_net), ``obs_mean, obs_var`` (VecNormalize ``obs_rms``), ``obs_clip``,
``obs_eps`` and ``meta`` (UTF-8 JSON as uint8).
"""

from __future__ import annotations

import json
import os

import numpy as np

FORMAT = "auvform-numpy-policy/1"
ACTIVATIONS = {"Tanh": np.tanh, "ReLU": lambda x: np.maximum(x, 0.0), "Identity": lambda x: x}


def _actor_layers(policy):
    """(weights, biases, activation names) of policy_net + action_net of an SB3 ActorCriticPolicy."""
    import torch.nn as nn

    ws, bs, acts = [], [], []
    pending = None
    for mod in policy.mlp_extractor.policy_net:
        if isinstance(mod, nn.Linear):
            if pending is not None:
                acts.append("Identity")
            ws.append(mod.weight.detach().cpu().numpy().astype(np.float64))
            bs.append(mod.bias.detach().cpu().numpy().astype(np.float64))
            pending = True
        else:
            name = type(mod).__name__
            if name not in ACTIVATIONS:
                raise ValueError(f"unsupported activation {name!r} in policy_net; supported: {sorted(ACTIVATIONS)}")
            acts.append(name)
            pending = None
    if pending is not None:
        acts.append("Identity")
    return ws, bs, acts


def residual_action(base, policy_action, scale, obs=None, gate_m=0.0):
    """The residual controller's action: clip(base + g * scale * clip(policy_action, -1, 1), -1, 1).

    ``gate_m`` > 0 makes the correction vanish on the formation: g = tanh(|e_xy| / gate_m) per
    follower (e_xy = observation indices 0-1), so at zero error the action is the Lyapunov law's
    and its certificate holds locally, while large errors (disturbances, model error) get the full
    learned correction. ``gate_m`` = 0 is the ungated residual (g = 1).
    """
    corr = scale * np.clip(np.asarray(policy_action, float), -1.0, 1.0)
    if gate_m > 0 and obs is not None:
        e = np.hypot(np.asarray(obs, float)[..., 0], np.asarray(obs, float)[..., 1])
        corr = corr * np.tanh(e / gate_m)[..., None]
    return np.clip(base + corr, -1.0, 1.0).astype(np.float32)


def export_policy(model, vecnormalize, meta: dict | None, path: str) -> str:
    """Write ``model``'s deterministic actor and ``vecnormalize``'s obs statistics to ``path`` (.npz)."""
    import auvform_env
    from auvform_env.observe import OBS_DIM, OBS_LAYOUT_VERSION, OBS_NAMES

    policy = model.policy
    if getattr(policy, "features_extractor_class", None) is not None:
        fe = type(policy.features_extractor).__name__
        if fe != "FlattenExtractor":
            raise ValueError(f"only FlattenExtractor policies can be exported, got {fe}")
    ws, bs, acts = _actor_layers(policy)
    arrays = {}
    for k, (w, b) in enumerate(zip(ws, bs)):
        arrays[f"W{k}"] = w
        arrays[f"b{k}"] = b
    arrays["W_out"] = policy.action_net.weight.detach().cpu().numpy().astype(np.float64)
    arrays["b_out"] = policy.action_net.bias.detach().cpu().numpy().astype(np.float64)
    if arrays["W_out"].shape[0] != 3:
        raise ValueError(f"expected 3 actions, got {arrays['W_out'].shape[0]}")
    if vecnormalize is not None and getattr(vecnormalize, "norm_obs", False):
        arrays["obs_mean"] = np.asarray(vecnormalize.obs_rms.mean, dtype=np.float64)
        arrays["obs_var"] = np.asarray(vecnormalize.obs_rms.var, dtype=np.float64)
        arrays["obs_clip"] = np.array(float(vecnormalize.clip_obs))
        arrays["obs_eps"] = np.array(float(vecnormalize.epsilon))
    else:
        arrays["obs_mean"] = np.zeros(OBS_DIM)
        arrays["obs_var"] = np.ones(OBS_DIM) - 1e-8
        arrays["obs_clip"] = np.array(np.inf)
        arrays["obs_eps"] = np.array(1e-8)
    meta = dict(meta or {})
    tc = meta.get("train_config", {})
    reserved = ("format", "obs_layout_version", "obs_names", "obs_dim", "action_mode", "control_dt", "residual",
                "residual_scale", "residual_gate_m", "action_repeat", "activations", "package_version",
                "algorithm")  # fmt: skip
    record = {
        **{k: v for k, v in meta.items() if k not in reserved},
        "format": FORMAT,
        "obs_layout_version": OBS_LAYOUT_VERSION,
        "obs_names": list(OBS_NAMES),
        "obs_dim": OBS_DIM,
        "action_mode": meta.get("action_mode", tc.get("action_mode", "velocity")),
        "control_dt": meta.get("control_dt", 0.02),
        "residual": bool(meta.get("residual", tc.get("residual", False))),
        "residual_scale": float(meta.get("residual_scale", tc.get("residual_scale", 0.0))),
        "residual_gate_m": float(meta.get("residual_gate_m", tc.get("residual_gate_m", 0.0))),
        "action_repeat": int(meta.get("action_repeat", tc.get("action_repeat", 1))),
        "activations": acts,
        "package_version": auvform_env.__version__,
        "algorithm": type(model).__name__,
    }
    arrays["meta"] = np.frombuffer(json.dumps(record, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    np.savez(path, **arrays)
    return path


class NumpyPolicy:
    """A shipped policy: ``act(obs (M, 15)) -> actions (M, 3)`` in [-1, 1], numpy only.

    Implements the follower-brain interface of :mod:`baselines.brains` (``act``, ``reset``,
    ``name``). Residual policies add their bounded correction to the three-input Lyapunov law
    computed from the same (raw) observation.
    """

    def __init__(self, arrays: dict, meta: dict, name: str | None = None):
        self.meta = meta
        self.weights = []
        k = 0
        while f"W{k}" in arrays:
            self.weights.append((np.asarray(arrays[f"W{k}"], float), np.asarray(arrays[f"b{k}"], float)))
            k += 1
        self.w_out = np.asarray(arrays["W_out"], float)
        self.b_out = np.asarray(arrays["b_out"], float)
        self.acts = [ACTIVATIONS[a] for a in meta["activations"]]
        self.obs_mean = np.asarray(arrays["obs_mean"], float)
        self.obs_var = np.asarray(arrays["obs_var"], float)
        self.obs_clip = float(arrays["obs_clip"])
        self.obs_eps = float(arrays["obs_eps"])
        self.residual = bool(meta.get("residual", False))
        self.residual_scale = float(meta.get("residual_scale", 0.0))
        self.residual_gate = float(meta.get("residual_gate_m", 0.0))
        self.action_mode = meta.get("action_mode", "velocity")
        self.control_dt = float(meta.get("control_dt", 0.02))
        self.action_repeat = int(meta.get("action_repeat", 1))
        self._held = None
        self._count = 0
        self.name = name or ("residual" if self.residual else "ppo")
        self._baseline = None
        if self.residual:
            from auvform_env.config import EnvConfig
            from baselines.brains import LyapunovFollower

            self._baseline = LyapunovFollower(
                "three-input", config=EnvConfig(action_mode=self.action_mode, control_dt=self.control_dt)
            )

    @classmethod
    def load(cls, path: str, expected_layout: int | None = None, name: str | None = None) -> NumpyPolicy:
        """Load ``path``; raise ValueError if its observation layout is not ``expected_layout``.

        ``expected_layout`` defaults to the installed :data:`auvform_env.batch.OBS_LAYOUT_VERSION`.
        """
        from auvform_env.observe import OBS_LAYOUT_VERSION

        if expected_layout is None:
            expected_layout = OBS_LAYOUT_VERSION
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        if "meta" not in arrays:
            raise ValueError(f"{path} is not an auvform policy file (no 'meta' record)")
        meta = json.loads(arrays.pop("meta").tobytes().decode("utf-8"))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{path}: unknown policy format {meta.get('format')!r}, expected {FORMAT!r}")
        layout = meta.get("obs_layout_version")
        if layout != expected_layout:
            raise ValueError(
                f"{path} was trained on observation layout {layout}, but layout {expected_layout} is expected "
                f"(auvform_env.batch.OBS_LAYOUT_VERSION); retrain or export the policy for this layout"
            )
        return cls(arrays, meta, name=name)

    def reset(self, seed=None):
        self._held = None
        self._count = 0
        if self._baseline is not None:
            self._baseline.reset(seed)

    def normalize(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=float)
        return np.clip((obs - self.obs_mean) / np.sqrt(self.obs_var + self.obs_eps), -self.obs_clip, self.obs_clip)

    def policy_action(self, obs_normalized) -> np.ndarray:
        """The network's deterministic (mean) action on normalised observations, clipped to [-1, 1]."""
        x = np.atleast_2d(np.asarray(obs_normalized, dtype=float))
        for (w, b), f in zip(self.weights, self.acts):
            x = f(x @ w.T + b)
        return np.clip(x @ self.w_out.T + self.b_out, -1.0, 1.0)

    def act(self, obs) -> np.ndarray:
        """Actions for observations (M, 15). With ``action_repeat`` k > 1 the policy part is recomputed
        every k calls and held in between (as in training); ``reset()`` restarts the count."""
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float32))
        if self.action_repeat > 1:
            if self._held is None or self._held.shape[0] != obs.shape[0] or self._count % self.action_repeat == 0:
                self._held = self.policy_action(self.normalize(obs))
            self._count += 1
            a = self._held
        else:
            a = self.policy_action(self.normalize(obs))
        if self.residual:
            a = residual_action(self._baseline.act(obs), a, self.residual_scale, obs, self.residual_gate)
        return a.astype(np.float32)

    def __repr__(self):
        return (f"NumpyPolicy(name={self.name!r}, layers={[w.shape for w, _ in self.weights]}, "
                f"residual={self.residual}, scale={self.residual_scale})")  # fmt: skip


__all__ = ["export_policy", "NumpyPolicy", "FORMAT"]
