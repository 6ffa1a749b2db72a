"""Shipped policies as plain arrays: :func:`export_policy` writes an ``.npz``, :class:`NumpyPolicy` runs it.

The file holds the deterministic actor of an SB3 ``MlpPolicy`` (``mlp_extractor.policy_net`` and
``action_net``: the mean action), the VecNormalize observation statistics and a JSON metadata
record (observation layout, sensing trained under, action mode, control period, residual flag and scale,
training config, package version). Every entry is a plain numeric / byte array, so
``np.load(path, allow_pickle=False)`` reads it and loading never unpickles anything.

Arrays: ``W0, b0, W1, b1, ...`` (hidden layers, ``W`` of shape (out, in) as torch stores it),
``W_out, b_out`` (action_net), ``obs_mean, obs_var`` (VecNormalize ``obs_rms``), ``obs_clip``,
``obs_eps`` and ``meta`` (UTF-8 JSON as uint8).

Layout and sensing. ``meta`` records the observation layout of the env trained on
(:meth:`auvform_env.perceive.ObsLayout.describe`: ``obs_layout_version``, ``n_neighbours``, ``obs_dim``,
``obs_names``) and the sensing it was trained under (``sensing``: :func:`agents.sensing_options.to_json`).
A file without ``n_neighbours`` / ``sensing`` (release 0.1, e.g. ``tests/data/layout1_*.npz``, layout 1)
means 0 neighbours and ``"ideal"``. The network's input size is the file's own ``obs_dim``.

:meth:`NumpyPolicy.load` is strict: before anything is decompressed it reads the zip directory and
every member's ``.npy`` header and refuses a file whose declared sizes exceed :data:`MAX_TOTAL_BYTES`
(or one array :data:`MAX_ARRAY_BYTES`); it then checks the whole layout (every array present,
hidden layers contiguous, shapes chained from the observation size to the 3 actions, one known
activation per hidden layer, every value finite, ``obs_var`` > 0, ``obs_clip`` > 0) and the metadata
record. Every failure is a one-line ``ValueError`` naming the field. With ``config=`` (an
:class:`~auvform_env.config.EnvConfig`) it also refuses a policy trained for another observation layout
(version, neighbour slots, size), action mode or control period, and one trained under another sensing unless
``allow_sensing_mismatch=True`` (:meth:`NumpyPolicy.check_compatible`).
"""

from __future__ import annotations

import json
import math
import os
import zipfile

import numpy as np

FORMAT = "auvform-numpy-policy/1"
ACTIVATIONS = {"Tanh": np.tanh, "ReLU": lambda x: np.maximum(x, 0.0), "Identity": lambda x: x}

MAX_TOTAL_BYTES = 64 * 2**20
"""refuse a policy file whose members declare more than this many uncompressed bytes in all"""
MAX_ARRAY_BYTES = 32 * 2**20
"""refuse a policy file with one array (as its ``.npy`` header declares it) larger than this"""
MAX_META_BYTES = 2**20
"""bound on the JSON metadata record"""
MAX_HIDDEN_LAYERS = 64
POLICY_INPUTS = ("observed", "estimated")
"""what a policy's network was trained on (meta ``policy_input``): the env's observation, or under sensing the
three-input law's leader estimate (:func:`estimated_input`; ``auvform train --policy-input estimated``)"""
POLICY_NEIGHBOURS = ("all", "followers")
"""what a layout-2 network's neighbour block holds (meta ``neighbours``): the env's K nearest vehicles as they are
(``"all"``, the default), or the other followers only (``"followers"``,
:func:`auvform_env.perceive.followers_only`): the policy then runs in an env of K + 1 slots and its network reads
the K nearest followers (``auvform train --neighbours followers``)"""
_FIXED = ("W_out", "b_out", "obs_mean", "obs_var", "obs_clip", "obs_eps", "meta")


def _inspect_npz(path: str) -> dict:
    """Member name -> (shape, dtype) from the zip directory and each ``.npy`` header, refusing any
    declared size over the caps before a byte of array data is decompressed."""
    from numpy.lib import format as npf

    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"{path}: not a policy file (not a readable .npz archive: {exc})") from None
    out = {}
    with zf:
        infos = zf.infolist()
        total = sum(i.file_size for i in infos)
        if total > MAX_TOTAL_BYTES:
            big = max(infos, key=lambda i: i.file_size)
            raise ValueError(f"{path}: members declare {total} uncompressed bytes ({big.filename!r}: "
                             f"{big.file_size}), over the {MAX_TOTAL_BYTES}-byte cap of a policy file")  # fmt: skip
        for info in infos:
            name = info.filename
            if not name.endswith(".npy") or "/" in name:
                raise ValueError(f"{path}: unexpected member {name!r} (a policy file holds only .npy arrays)")
            key = name[:-4]
            if key in out:
                raise ValueError(f"{path}: array {key!r} appears twice")
            if info.file_size > MAX_ARRAY_BYTES:
                raise ValueError(f"{path}: array {key!r} declares {info.file_size} bytes, over the "
                                 f"{MAX_ARRAY_BYTES}-byte cap")  # fmt: skip
            try:
                with zf.open(info) as fh:
                    version = npf.read_magic(fh)
                    if version == (1, 0):
                        shape, fortran, dtype = npf.read_array_header_1_0(fh, max_header_size=10_000)
                    elif version == (2, 0):
                        shape, fortran, dtype = npf.read_array_header_2_0(fh, max_header_size=10_000)
                    else:
                        raise ValueError(f"unsupported .npy version {version}")
                    header_len = fh.tell()
            except (ValueError, OSError, EOFError, zipfile.BadZipFile, SyntaxError) as exc:
                msg = " ".join(str(exc).split())
                raise ValueError(f"{path}: array {key!r} has an unreadable .npy header ({msg})") from None
            if dtype.hasobject or dtype.kind not in "fiub":
                raise ValueError(f"{path}: array {key!r} has dtype {dtype}, expected a plain numeric dtype")
            if len(shape) > 2 or any(int(d) < 0 for d in shape):
                raise ValueError(f"{path}: array {key!r} has shape {shape}, expected at most 2 dimensions")
            nbytes = math.prod(int(d) for d in shape) * dtype.itemsize
            if nbytes > MAX_ARRAY_BYTES or nbytes != info.file_size - header_len:
                raise ValueError(f"{path}: array {key!r} declares shape {shape} ({nbytes} bytes) but its member "
                                 f"holds {info.file_size - header_len} bytes (cap {MAX_ARRAY_BYTES})")  # fmt: skip
            out[key] = (tuple(int(d) for d in shape), dtype)
    return out


def _finite_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def policy_layout(meta, where: str = "policy"):
    """The :class:`~auvform_env.perceive.ObsLayout` a metadata record declares (``n_neighbours`` absent: 0);
    ValueError naming the field when the version, the neighbour count, ``obs_dim`` or ``obs_names`` is wrong."""
    from auvform_env.perceive import LAYOUTS, MAX_NEIGHBOURS, ObsLayout

    lay = meta.get("obs_layout_version")
    if not isinstance(lay, int) or isinstance(lay, bool):
        raise ValueError(f"{where}: meta obs_layout_version must be an int, got {lay!r}")
    if lay not in LAYOUTS:
        raise ValueError(f"{where}: meta obs_layout_version is {lay}, an unknown observation layout (known: "
                         f"{list(LAYOUTS)}); retrain or export the policy for a known layout")  # fmt: skip
    k = meta.get("n_neighbours", 0)
    if not (isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= MAX_NEIGHBOURS):
        raise ValueError(f"{where}: meta n_neighbours must be an int in [0, {MAX_NEIGHBOURS}], got {k!r}")
    if lay == 1 and k != 0:
        raise ValueError(f"{where}: meta n_neighbours is {k}, but observation layout 1 has no neighbour slots")
    layout = ObsLayout(lay, k)
    if "obs_dim" in meta and meta["obs_dim"] != layout.dim:
        raise ValueError(f"{where}: meta obs_dim is {meta['obs_dim']!r}, but observation layout {lay} with {k} "
                         f"neighbours has {layout.dim} entries")  # fmt: skip
    if "obs_names" in meta and meta["obs_names"] != list(layout.names):
        raise ValueError(f"{where}: meta obs_names do not match observation layout {lay} with {k} neighbours "
                         f"({layout.dim} entries: {', '.join(layout.names[:3])}, ...); the file was made for "
                         "another observation layout")  # fmt: skip
    return layout


def policy_sensing(meta, where: str = "policy"):
    """The :class:`~auvform_env.sensing.SensingSpec` a metadata record was trained under (absent: ideal)."""
    from .sensing_options import from_json

    return from_json(meta.get("sensing", "ideal"), f"{where}: meta sensing")


def validate_meta(meta, where: str = "policy") -> dict:
    """Check the metadata record's fields; returns it. Raises ValueError naming the field."""
    from auvform_env.config import ACTION_MODES

    if not isinstance(meta, dict):
        raise ValueError(f"{where}: meta must be a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise ValueError(f"{where}: unknown policy format {meta.get('format')!r}, expected {FORMAT!r}")
    policy_layout(meta, where)
    policy_sensing(meta, where)
    if meta.get("action_mode", "velocity") not in ACTION_MODES:
        raise ValueError(f"{where}: meta action_mode must be one of {ACTION_MODES}, got {meta.get('action_mode')!r}")
    dt = meta.get("control_dt", 0.02)
    if not (_finite_number(dt) and dt > 0):
        raise ValueError(f"{where}: meta control_dt must be a finite number > 0 (s), got {dt!r}")
    if not isinstance(meta.get("residual", False), bool):
        raise ValueError(f"{where}: meta residual must be true or false, got {meta.get('residual')!r}")
    for key in ("residual_scale", "residual_gate_m"):
        v = meta.get(key, 0.0)
        if not (_finite_number(v) and v >= 0):
            raise ValueError(f"{where}: meta {key} must be a finite number >= 0, got {v!r}")
    if meta.get("residual", False) and not meta.get("residual_scale", 0.0) > 0:
        raise ValueError(f"{where}: meta residual_scale must be > 0 for a residual policy, got "
                         f"{meta.get('residual_scale')!r}")  # fmt: skip
    if meta.get("policy_input", "observed") not in POLICY_INPUTS:
        raise ValueError(f"{where}: meta policy_input must be one of {POLICY_INPUTS}, got {meta.get('policy_input')!r}")
    nbs = meta.get("neighbours", "all")
    if nbs not in POLICY_NEIGHBOURS:
        raise ValueError(f"{where}: meta neighbours must be one of {POLICY_NEIGHBOURS}, got {nbs!r}")
    if nbs == "followers" and not (meta.get("obs_layout_version") == 2 and meta.get("n_neighbours", 0) >= 1):
        raise ValueError(f"{where}: meta neighbours 'followers' needs obs_layout_version 2 with n_neighbours >= 1, "
                         f"got {meta.get('obs_layout_version')!r} with {meta.get('n_neighbours')!r}")  # fmt: skip
    if meta.get("policy_input") == "estimated" and meta.get("obs_layout_version") != 2:
        raise ValueError(f"{where}: meta policy_input 'estimated' needs obs_layout_version 2, got "
                         f"{meta.get('obs_layout_version')!r}")  # fmt: skip
    rep = meta.get("action_repeat", 1)
    if not (isinstance(rep, int) and not isinstance(rep, bool) and rep >= 1):
        raise ValueError(f"{where}: meta action_repeat must be an int >= 1, got {rep!r}")
    acts = meta.get("activations")
    if not (isinstance(acts, list) and all(isinstance(a, str) for a in acts)):
        raise ValueError(f"{where}: meta activations must be a list of names, got {acts!r}")
    unknown = [a for a in acts if a not in ACTIVATIONS]
    if unknown:
        raise ValueError(f"{where}: meta activations has unknown names {unknown}; known: {sorted(ACTIVATIONS)}")
    return meta


def validate_arrays(arrays: dict, meta: dict, where: str = "policy") -> int:
    """Check the network layout of ``arrays`` (without ``meta``) against ``meta``; returns the hidden-layer count.

    The input size is the layout's (:func:`policy_layout`). Raises ValueError naming the offending array or field.
    """
    dim = policy_layout(meta, where).dim

    hidden = sorted(int(k[1:]) for k in arrays if k[:1] in "Wb" and k[1:].isdigit())
    n = max(hidden) + 1 if hidden else 0
    if n > MAX_HIDDEN_LAYERS:
        raise ValueError(f"{where}: {n} hidden layers, over the bound of {MAX_HIDDEN_LAYERS}")
    required = [f"{c}{i}" for i in range(n) for c in "Wb"] + [k for k in _FIXED if k != "meta"]
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing arrays {missing} (hidden layers must be W0, b0 ... W{{k}}, b{{k}} "
                         f"without gaps, plus {', '.join(_FIXED)})")  # fmt: skip
    extra = sorted(set(arrays) - set(required))
    if extra:
        raise ValueError(f"{where}: unexpected arrays {extra}")
    for k in required:
        a = arrays[k]
        if not (isinstance(a, np.ndarray) and a.dtype.kind in "fiu"):
            raise ValueError(f"{where}: array {k!r} must be a numeric array, got {getattr(a, 'dtype', type(a))}")
    acts = meta.get("activations", [])
    if len(acts) != n:
        raise ValueError(f"{where}: meta activations has {len(acts)} entries ({acts}) for {n} hidden layers "
                         f"(one per layer W0..W{n - 1})")  # fmt: skip
    fan_in = dim
    for k in [f"W{i}" for i in range(n)] + ["W_out"]:
        w, b = arrays[k], arrays["b" + k[1:]]
        if w.ndim != 2 or w.shape[1] != fan_in:
            src = "the observation size" if k == "W0" or n == 0 else "the previous layer's width"
            raise ValueError(f"{where}: array {k!r} has shape {w.shape}, expected (width, {fan_in}) ({src})")
        if b.shape != (w.shape[0],):
            raise ValueError(f"{where}: array {'b' + k[1:]!r} has shape {b.shape}, expected ({w.shape[0]},) "
                             f"to match {k!r} {w.shape}")  # fmt: skip
        fan_in = w.shape[0]
    if arrays["W_out"].shape[0] != 3:
        raise ValueError(f"{where}: array 'W_out' has shape {arrays['W_out'].shape}, expected 3 outputs (actions)")
    for k in ("obs_mean", "obs_var"):
        if arrays[k].shape != (dim,):
            raise ValueError(f"{where}: array {k!r} has shape {arrays[k].shape}, expected ({dim},) "
                             "(the observation size)")  # fmt: skip
    for k in ("obs_clip", "obs_eps"):
        if arrays[k].size != 1 or arrays[k].ndim > 1:
            raise ValueError(f"{where}: array {k!r} has shape {arrays[k].shape}, expected a scalar")
    for k in required:
        if k != "obs_clip" and not np.all(np.isfinite(arrays[k])):
            raise ValueError(f"{where}: array {k!r} has non-finite values (NaN or inf)")
    if not np.all(arrays["obs_var"] > 0):
        raise ValueError(f"{where}: array 'obs_var' must be > 0 everywhere, min is {float(arrays['obs_var'].min())}")
    clip = float(arrays["obs_clip"].reshape(()))
    if not clip > 0:  # +inf (no clipping) is allowed
        raise ValueError(f"{where}: array 'obs_clip' must be > 0, got {clip}")
    eps = float(arrays["obs_eps"].reshape(()))
    if not eps >= 0:
        raise ValueError(f"{where}: array 'obs_eps' must be >= 0, got {eps}")
    return n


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


def residual_action(base, policy_action, scale, obs=None, gate_m=0.0, margin_m=0.0):
    """The residual controller's action: clip(base + g * scale * clip(policy_action, -1, 1), -1, 1).

    ``gate_m`` > 0 makes the correction vanish on the formation: g = tanh(max(|e_xy| - margin_m, 0) / gate_m)
    per follower (e_xy = observation indices 0-1), so at zero error the action is the Lyapunov law's
    and its certificate holds locally, while large errors (disturbances, model error) get the full
    learned correction. ``gate_m`` = 0 is the ungated residual (g = 1). ``margin_m`` (m) > 0 keeps the
    correction off while the error is within it: an ideal-trained residual under sensing, whose error is an
    estimate (:meth:`NumpyPolicy.estimating`); 0, the training's gate, is g = tanh(|e_xy| / gate_m) bit for bit.
    """
    corr = scale * np.clip(np.asarray(policy_action, float), -1.0, 1.0)
    if gate_m > 0 and obs is not None:
        e = np.hypot(np.asarray(obs, float)[..., 0], np.asarray(obs, float)[..., 1])
        corr = corr * np.tanh(np.maximum(e - margin_m, 0.0) / gate_m)[..., None]
    return np.clip(base + corr, -1.0, 1.0).astype(np.float32)


def outside_envelope(x, obs_mean, obs_var, obs_eps, obs_clip, n: int = 15) -> np.ndarray:
    """(M,) bool: rows of the network input ``x`` (M, D) whose own-state part (the first ``n`` entries, layout
    1's: the follower's Eq. 24 error, its velocities and the leader's) reaches the normaliser's clip in some entry,
    |x - mean| / sqrt(var + eps) >= clip: a state the training never visited closely enough for the normaliser to
    tell it from its neighbours (the clip is 10 training standard deviations)."""
    z = (np.asarray(x, float)[:, :n] - obs_mean[:n]) / np.sqrt(obs_var[:n] + obs_eps)
    return np.abs(z).max(axis=1) >= obs_clip


def estimated_input(obs, est, net_layout) -> np.ndarray:
    """The network input of observations ``obs`` (M, >= 19, layout 2) read through the leader estimate ``est``
    (:class:`~baselines.estimators.Estimate` of the same rows): layout 1's 15 entries of the estimated leader
    (:func:`~baselines.estimators.estimated_observation`), then for a layout-2 network ideal sensing's ages and
    validity flags (0, 0, 1, 1) and ``obs``'s neighbour block as it is; ``net_layout.dim`` entries, float32."""
    from baselines.estimators import estimated_observation

    x = np.array(obs[:, : net_layout.dim], dtype=np.float32)
    x[:, :15] = estimated_observation(obs, est)
    if net_layout.version == 2:
        x[:, 15:19] = (0.0, 0.0, 1.0, 1.0)
    return x


def _layout_of_width(dim: int):
    """The layout whose observation has ``dim`` entries: 15 is layout 1, 19 + 6 K layout 2 with K neighbours."""
    from auvform_env.perceive import NB0, NBW, ObsLayout

    if dim == ObsLayout(1).dim:
        return ObsLayout(1, 0)
    if dim >= NB0 and (dim - NB0) % NBW == 0:
        return ObsLayout(2, (dim - NB0) // NBW)
    raise ValueError(f"a network input of {dim} entries is no observation layout's (15, or 19 + 6 K)")


def export_policy(model, vecnormalize, meta: dict | None, path: str, config=None) -> str:
    """Write ``model``'s deterministic actor and ``vecnormalize``'s obs statistics to ``path`` (.npz).

    ``config``: the :class:`~auvform_env.config.EnvConfig` trained on; its observation layout
    (``config.layout.describe()``), sensing (:func:`agents.sensing_options.to_json`), action mode and control
    period are recorded (``meta`` keys cannot override the layout or the sensing). Without it the layout is the
    one of the network's input size and the sensing is recorded as ``"ideal"``.
    """
    import auvform_env

    from .sensing_options import to_json

    policy = model.policy
    # a MAPPO policy (agents.mappo.MAPPOPolicy): its actor reads the first local_dim entries of the observation;
    # the export is that actor with the statistics of those entries, the same form as IPPO's
    local_dim = getattr(policy, "local_dim", None)
    if local_dim is None and getattr(policy, "features_extractor_class", None) is not None:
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
    width = arrays["W0"].shape[1] if ws else arrays["W_out"].shape[1]
    layout = config.layout if config is not None else _layout_of_width(width)
    if layout.dim != width:
        raise ValueError(f"config's observation layout {layout.version} with {layout.n_neighbours} neighbours has "
                         f"{layout.dim} entries, but the network takes {width}")  # fmt: skip
    if vecnormalize is not None and getattr(vecnormalize, "norm_obs", False):
        arrays["obs_mean"] = np.asarray(vecnormalize.obs_rms.mean, dtype=np.float64)[:local_dim]
        # a GainVecNormalize (agents.engines.sb3, error_obs_gain) folds its gain into the variance
        var = vecnormalize.exported_obs_var() if hasattr(vecnormalize, "exported_obs_var") else vecnormalize.obs_rms.var
        arrays["obs_var"] = np.asarray(var, dtype=np.float64)[:local_dim]
        arrays["obs_clip"] = np.array(float(vecnormalize.clip_obs))
        arrays["obs_eps"] = np.array(float(vecnormalize.epsilon))
    else:
        arrays["obs_mean"] = np.zeros(layout.dim)
        arrays["obs_var"] = np.ones(layout.dim) - 1e-8
        arrays["obs_clip"] = np.array(np.inf)
        arrays["obs_eps"] = np.array(1e-8)
    meta = dict(meta or {})
    tc = meta.get("train_config", {})
    reserved = ("format", "obs_layout_version", "n_neighbours", "obs_names", "obs_dim", "sensing", "action_mode",
                "control_dt", "residual", "residual_scale", "residual_gate_m", "action_repeat", "activations",
                "package_version", "algorithm")  # fmt: skip
    env_mode = config.action_mode if config is not None else tc.get("action_mode", "velocity")
    record = {
        **{k: v for k, v in meta.items() if k not in reserved},
        "format": FORMAT,
        **layout.describe(),
        "sensing": to_json(config.sensing if config is not None else "ideal"),
        "action_mode": meta.get("action_mode", env_mode),
        "control_dt": meta.get("control_dt", float(config.control_dt) if config is not None else 0.02),
        "residual": bool(meta.get("residual", tc.get("residual", False))),
        "residual_scale": float(meta.get("residual_scale", tc.get("residual_scale", 0.0))),
        "residual_gate_m": float(meta.get("residual_gate_m", tc.get("residual_gate_m", 0.0))),
        "action_repeat": int(meta.get("action_repeat", tc.get("action_repeat", 1))),
        "activations": acts,
        "package_version": auvform_env.__version__,
        "algorithm": "MAPPO" if local_dim is not None else type(model).__name__,
    }
    arrays["meta"] = np.frombuffer(json.dumps(record, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    d = os.path.dirname(path)
    if d:
        os.makedirs(d, exist_ok=True)
    np.savez(path, **arrays)
    return path


def _describe_layout(layout) -> str:
    if layout.version == 1:
        return f"layout 1 ({layout.dim} floats)"
    return f"layout 2 with {layout.n_neighbours} neighbours ({layout.dim} floats)"


class NumpyPolicy:
    """A shipped policy: ``act(obs (M, D)) -> actions (M, 3)`` in [-1, 1], numpy only (D = ``layout.dim``).

    Implements the follower-brain interface of :mod:`baselines.brains` (``act``, ``reset``,
    ``name``). Residual policies add their bounded correction to the three-input Lyapunov law
    computed from the same (raw) observation. ``layout`` (:class:`~auvform_env.perceive.ObsLayout`) and
    ``sensing`` (:class:`~auvform_env.sensing.SensingSpec`) are what it was trained on.
    """

    def __init__(self, arrays: dict, meta: dict, name: str | None = None, where: str = "policy"):
        arrays = {k: v for k, v in arrays.items() if k != "meta"}
        validate_meta(meta, where)
        n_hidden = validate_arrays(arrays, meta, where)
        self.meta = meta
        self.net_layout = policy_layout(meta, where)  # what its network reads (the file's)
        self.followers_only = meta.get("neighbours", "all") == "followers"  # POLICY_NEIGHBOURS
        self.layout = self._env_layout()  # what the policy reads from the env; estimating() may change it
        self.sensing = policy_sensing(meta, where)
        self.estimated = False  # under sensing the network reads the leader estimate, not the sensed values
        self.trained_input = meta.get("policy_input", "observed")  # POLICY_INPUTS: what it was trained on
        self._estimator = None
        self.weights = [(np.asarray(arrays[f"W{k}"], float), np.asarray(arrays[f"b{k}"], float))
                        for k in range(n_hidden)]  # fmt: skip
        self.w_out = np.asarray(arrays["W_out"], float)
        self.b_out = np.asarray(arrays["b_out"], float)
        self.acts = [ACTIVATIONS[a] for a in meta["activations"]]
        self.obs_mean = np.asarray(arrays["obs_mean"], float)
        self.obs_var = np.asarray(arrays["obs_var"], float)
        self.obs_clip = float(np.asarray(arrays["obs_clip"]).reshape(()))
        self.obs_eps = float(np.asarray(arrays["obs_eps"]).reshape(()))
        self.residual = bool(meta.get("residual", False))
        self.residual_scale = float(meta.get("residual_scale", 0.0))
        self.residual_gate = float(meta.get("residual_gate_m", 0.0))
        self.gate_margin = 0.0  # m: residual_action's margin_m; estimating() sets it
        self.action_mode = meta.get("action_mode", "velocity")
        self.control_dt = float(meta.get("control_dt", 0.02))
        self.action_repeat = int(meta.get("action_repeat", 1))
        self._held = None
        self._count = 0
        self.name = name or ("residual" if self.residual else "ppo")
        self.config = None  # the env this policy runs in, once bound (load(config=...), bind)
        self._baseline = None
        if self.residual:
            from auvform_env.config import EnvConfig

            self._set_baseline(EnvConfig(action_mode=self.action_mode, control_dt=self.control_dt,
                                         obs_layout=self.layout.version, n_neighbours=self.layout.n_neighbours,
                                         sensing=self.sensing))  # fmt: skip

    def _env_layout(self, n_neighbours: int | None = None):
        """The env layout this policy reads: the network's, or with a followers-only block one slot more (the
        leader's, dropped before the network; :func:`auvform_env.perceive.followers_only`). ``n_neighbours``:
        the network's slots (default the file's)."""
        from auvform_env.perceive import ObsLayout

        net = self.net_layout
        if net.version == 1 and n_neighbours is None:
            return net
        k = net.n_neighbours if n_neighbours is None else n_neighbours
        return ObsLayout(2, k + 1 if self.followers_only else k)

    def _set_baseline(self, config) -> None:
        from baselines.brains import LyapunovFollower

        self._baseline = LyapunovFollower("three-input", config=config)

    @classmethod
    def load(cls, path: str, expected_layout: int | None = None, name: str | None = None, config=None,
             allow_sensing_mismatch: bool = False) -> NumpyPolicy:  # fmt: skip
        """Load ``path`` strictly (see the module docstring); every refusal is a one-line ValueError.

        ``expected_layout``: refuse a file of another observation layout version (default: any known one).
        ``config`` (an :class:`~auvform_env.config.EnvConfig`): also refuse a policy whose observation layout,
        action mode or control period differs from that env's, or, unless ``allow_sensing_mismatch``, that was
        trained under another sensing (:meth:`check_compatible`); the policy is then bound to it (:meth:`bind`).
        """
        header = _inspect_npz(path)  # sizes bounded before anything is decompressed
        if "meta" not in header:
            raise ValueError(f"{path} is not an auvform policy file (no 'meta' record)")
        missing = [k for k in _FIXED if k not in header]
        if missing:
            raise ValueError(f"{path}: missing arrays {missing}")
        if header["meta"][1] != np.uint8 or len(header["meta"][0]) != 1 or header["meta"][0][0] > MAX_META_BYTES:
            raise ValueError(f"{path}: 'meta' must be a 1-D uint8 array of at most {MAX_META_BYTES} bytes, "
                             f"got shape {header['meta'][0]} {header['meta'][1]}")  # fmt: skip
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise ValueError(f"{path}: unreadable array data ({' '.join(str(exc).split())})") from None
        try:
            meta = json.loads(arrays.pop("meta").tobytes().decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: 'meta' is not UTF-8 JSON ({exc})") from None
        validate_meta(meta, path)
        layout = meta.get("obs_layout_version")
        if expected_layout is not None and layout != expected_layout:
            raise ValueError(f"{path} was trained on observation layout {layout}, but layout {expected_layout} is "
                             "expected; retrain or export the policy for this layout")  # fmt: skip
        pol = cls(arrays, meta, name=name, where=path)
        pol.path = path
        if config is not None:
            pol.check_compatible(config, allow_sensing_mismatch=allow_sensing_mismatch)
            pol.bind(config)
        return pol

    def check_compatible(self, config, allow_sensing_mismatch: bool = False) -> None:
        """Raise ValueError (one line, naming the field, the policy's value and the env's) unless this policy
        was made for ``config``'s observation layout (version, neighbour slots, size), action mode and control
        period, and (unless ``allow_sensing_mismatch``) trained under ``config``'s sensing."""
        from .sensing_options import describe, same

        where = getattr(self, "path", None) or f"policy {self.name!r}"
        mine, env = self.layout, config.layout
        if (mine.version, mine.n_neighbours, mine.dim) != (env.version, env.n_neighbours, env.dim):
            fix = f"obs_layout={mine.version}" + (f", n_neighbours={mine.n_neighbours}" if mine.version == 2 else "")
            raise ValueError(f"{where}: the policy reads observation {_describe_layout(mine)} but the env's is "
                             f"{_describe_layout(env)}; build the env with {fix} (auvform evaluate runs each policy "
                             "on its own layout) or retrain the policy on this layout")  # fmt: skip
        checks = (
            ("action_mode", self.action_mode, config.action_mode),
            ("control_dt", self.control_dt, float(config.control_dt)),
        )
        for field, mine, env in checks:
            same_value = math.isclose(mine, env, rel_tol=1e-9, abs_tol=0.0) if field == "control_dt" else mine == env
            if not same_value:
                raise ValueError(f"{where}: policy {field} is {mine!r} but the env's is {env!r}; "
                                 f"use a policy trained for this env")  # fmt: skip
        if not allow_sensing_mismatch and not same(self.sensing, config.sensing):
            raise ValueError(f"{where}: policy was trained under sensing {describe(self.sensing)} but the env's "
                             f"sensing is {describe(config.sensing)}; pass allow_sensing_mismatch=True to run it under "
                             "this sensing anyway (a robustness test), or retrain it under this sensing")  # fmt: skip

    def bind(self, config) -> NumpyPolicy:
        """Run in ``config``'s env: a residual policy's Lyapunov part gets that env's config (its sensing: the
        estimator must know what the env measures). A policy trained on the estimate (meta ``policy_input``
        "estimated") reads it again under any sensing but ideal. Call :meth:`check_compatible` first."""
        self.config = config
        self.layout = self._env_layout()  # a policy bound again after estimating() reads its own layout again
        self.estimated, self._estimator = False, None
        self.gate_margin = 0.0
        if self.residual:
            self._set_baseline(config)
        if self.trained_input == "estimated" and config.sensing.mode != "ideal":
            self._read_estimate(config)
        return self

    def _read_estimate(self, config) -> None:
        """Feed the network the leader estimate from now on (a residual's law holds the estimator)."""
        self.estimated = True
        if not self.residual:
            from auvform_env.params import Gains
            from baselines.brains import leader_estimator

            self._estimator = leader_estimator(config, Gains().a)

    def estimating(self, config) -> NumpyPolicy:
        """Run this policy, trained under ideal sensing, in ``config``'s env under another sensing, on the
        leader estimate of :class:`~baselines.estimators.LeaderEstimator` (the three-input law's), rather than on
        the raw sensed values it never saw in training (held poses, zero leader velocities under the scanner).

        The env is observation layout 2 with the network's neighbour slots (a layout-1 network: ``config``'s,
        which it does not read; a safety filter perceives them): its ages and validity flags are what the
        estimator needs. Every control step the network reads layout 1's 15 entries of the estimated leader
        (:func:`~baselines.estimators.estimated_observation`), then, for a layout-2 network, ideal sensing's
        ages and flags (0, 0, 1, 1) and the sensed neighbour block as it is; a residual's gate reads the
        estimated error, and its law the same estimate (one estimator). A follower with no leader pose yet gets
        the zero action, as the law commands zero velocity. A residual adds its correction only inside its
        training envelope (:func:`outside_envelope`; outside it the action is the law's): a message that corrects
        the leader estimate by metres puts the follower at once in a state of several metres' error and a large
        heading error, where the ideal-trained residual never was. Measured under "acoustic" on F3-1@none seed 4:
        after such a jump the residual cancelled most of the law's saturated yaw rate and the follower ran to
        11.7 m from its slot (the law alone: 0.26 m). Under ideal sensing nothing changes (use :meth:`bind`;
        the rule is not applied there: on issue 12's 300-episode ideal table it would hold on 2.3 % of
        follower-steps, in start transients, and move no cell's mean by more than 4e-4 relative). Under sensing
        it holds on about 10 % of follower-steps under "acoustic". Training does not apply it (the sb3 and
        RLlib wrappers add the correction everywhere): a residual trained under sensing runs here under a rule
        its training did not have.

        A gated residual's gate is moved out by its own width here (``gate_margin`` = ``residual_gate_m``;
        :func:`residual_action`'s ``margin_m``): g = tanh(max(|e| - g_m, 0) / g_m) on the estimated error. In
        training the error was the truth and the gate shut on the formation; under sensing the estimated error
        of a follower on its slot is the estimate's noise, of the gate's order (the scanner's 5 deg heading noise
        moves a slot 3.5 m off by 0.3 m), and held the gate half open, adding corrections the network learned for
        metres of true error. Measured under scanner+acoustic (residual+cbf, seeds 0-9; session 19,
        docs/results/targets/README.md): F4@none +6.9 % -> +0.7 % over the law, sine@realistic +6.2 -> +1.9 %,
        random-3 +12.9 -> +12.5 %; under both scanner modes uncertainty@realistic seed 8 now collides in the
        16x-mass window, a cell where the filtered law collides in 2 of 20 unseen seeds. One value was tried (the
        gate's own width), not swept. Returns self, bound to the layout-2 config.
        """
        import dataclasses

        if self.sensing.mode != "ideal" or config.sensing.mode == "ideal":
            raise ValueError(f"policy {self.name!r}: estimating() runs a policy trained under ideal sensing in an "
                             f"env with sensing; trained under {self.sensing.mode!r}, "
                             f"env {config.sensing.mode!r}")  # fmt: skip
        net = self.net_layout
        lay = self._env_layout(None if net.version == 2 else config.n_neighbours)
        cfg = dataclasses.replace(config, obs_layout=2, n_neighbours=lay.n_neighbours)
        self.bind(cfg)
        self.layout = lay
        self.check_compatible(cfg, allow_sensing_mismatch=True)
        self._read_estimate(cfg)
        self.gate_margin = self.residual_gate
        return self

    def _network_input(self, obs, est):
        """The network's observation: ``obs`` itself; with a followers-only block (meta ``neighbours``)
        :func:`auvform_env.perceive.followers_only` of it; and when reading the estimate (:meth:`estimating`, a
        policy trained on it) :func:`estimated_input` of that."""
        if self.followers_only:
            from auvform_env.perceive import followers_only

            obs = followers_only(obs, self.net_layout.n_neighbours)
        return estimated_input(obs, est, self.net_layout) if self.estimated else obs

    def reset(self, seed=None):
        self._held = None
        self._count = 0
        if self._baseline is not None:
            self._baseline.reset(seed)
        if self._estimator is not None:
            self._estimator.reset()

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
        """Actions for observations (M, ``layout.dim``). With ``action_repeat`` k > 1 the policy part is
        recomputed every k calls and held in between (as in training); ``reset()`` restarts the count."""
        obs = np.atleast_2d(np.asarray(obs, dtype=np.float32))
        if obs.ndim != 2 or obs.shape[1] != self.layout.dim:
            raise ValueError(f"policy {self.name!r} takes observations of {_describe_layout(self.layout)}, got shape "
                             f"{obs.shape}; run it in an env with that layout")  # fmt: skip
        base = est = None
        if self.residual:
            base, est = self._baseline.act_and_estimate(obs)  # every step: the estimator integrates per call
        elif self._estimator is not None:
            est = self._estimator(np.asarray(obs, dtype=float))
        x = self._network_input(obs, est)
        if self.action_repeat > 1:
            if self._held is None or self._held.shape[0] != obs.shape[0] or self._count % self.action_repeat == 0:
                self._held = self.policy_action(self.normalize(x))
            self._count += 1
            a = self._held
        else:
            a = self.policy_action(self.normalize(x))
        if self.residual:
            if self.estimated:  # under sensing: no correction outside the training envelope (estimating())
                a = np.where(outside_envelope(x, self.obs_mean, self.obs_var, self.obs_eps, self.obs_clip)[:, None],
                             0.0, a)  # fmt: skip
            a = residual_action(base, a, self.residual_scale, x, self.residual_gate, self.gate_margin)
        if self.estimated:
            a = np.where(est.hold[:, None], 0.0, a)  # no leader pose yet: stop and wait, as the law does
        return a.astype(np.float32)

    def __repr__(self):
        return (f"NumpyPolicy(name={self.name!r}, layers={[w.shape for w, _ in self.weights]}, "
                f"residual={self.residual}, scale={self.residual_scale})")  # fmt: skip


__all__ = ["export_policy", "NumpyPolicy", "FORMAT", "validate_meta", "validate_arrays", "estimated_input",
           "outside_envelope", "POLICY_INPUTS", "POLICY_NEIGHBOURS"]  # fmt: skip
