"""The strict policy loader: the shipped files load, and every tampered file is refused with a ValueError
naming the field (never a KeyError, never a silent fallback, never a large allocation)."""

from __future__ import annotations

import json
import os
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from numpy.lib import format as npf

from agents.policy import MAX_TOTAL_BYTES, NumpyPolicy
from auvform_env.config import EnvConfig

POLICY_DIR = os.path.join(os.path.dirname(__file__), "..", "agents", "policies")
SHIPPED = [os.path.join(POLICY_DIR, f) for f in ("ppo_velocity.npz", "residual_velocity.npz")]
PPO = SHIPPED[0]


def _arrays(path=PPO):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes().decode())
    return arrays, meta


def _write(tmp_path, arrays, meta, name="p.npz"):
    path = str(tmp_path / name)
    out = dict(arrays)
    if meta is not None:
        out["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    np.savez(path, **out)
    return path


@pytest.mark.parametrize("path", SHIPPED, ids=os.path.basename)
def test_shipped_policies_load_strictly(path):
    pol = NumpyPolicy.load(path, config=EnvConfig())
    assert [w.shape for w, _ in pol.weights] == [(64, 15), (64, 64)]
    pol.check_compatible(EnvConfig(limits="none"))
    a = pol.act(np.zeros((2, 15), np.float32))
    assert a.shape == (2, 3) and np.all(np.isfinite(a))


def _drop(*keys):
    return lambda a, m: ({k: v for k, v in a.items() if k not in keys}, m)


def _set_array(key, fn):
    def f(a, m):
        a = dict(a)
        a[key] = fn(a[key].copy())
        return a, m

    return f


def _set_meta(key, value):
    def f(a, m):
        m = dict(m)
        if value is _DEL:
            del m[key]
        else:
            m[key] = value
        return a, m

    return f


_DEL = object()


def _nan_at(x, idx=(3, 5)):
    x[idx] = np.nan
    return x


def _gap(a, m):  # W0, b0, W2, b2: the second hidden layer renamed past a gap
    a = dict(a)
    a["W2"], a["b2"] = a.pop("W1"), a.pop("b1")
    return a, m


def _extra(a, m):
    return {**a, "W_extra": np.zeros(3)}, m


TAMPERED = {
    # what was changed: (transform, expected text in the message)
    "W1 removed": (_drop("W1"), r"missing arrays \['W1'\]"),
    "W1 and b1 removed": (_drop("W1", "b1"), "activations"),
    "b0 removed": (_drop("b0"), r"missing arrays \['b0'\]"),
    "hidden-layer gap": (_gap, r"missing arrays \['W1', 'b1'\]"),
    "activations shortened": (_set_meta("activations", ["Tanh"]), "activations"),
    "activations lengthened": (_set_meta("activations", ["Tanh"] * 3), "activations"),
    "unknown activation": (_set_meta("activations", ["Tanh", "GELU"]), "activations.*GELU"),
    "activations missing": (_set_meta("activations", _DEL), "activations"),
    "NaN weight": (_set_array("W1", _nan_at), "'W1'.*non-finite"),
    "inf bias": (_set_array("b_out", lambda x: x * np.inf), "'b_out'.*non-finite"),
    "NaN obs_mean": (_set_array("obs_mean", lambda x: _nan_at(x, 2)), "'obs_mean'.*non-finite"),
    "negative obs_var": (_set_array("obs_var", lambda x: -x), "'obs_var'"),
    "zero obs_var": (_set_array("obs_var", lambda x: x * 0), "'obs_var'"),
    "zero obs_clip": (_set_array("obs_clip", lambda x: x * 0), "'obs_clip'"),
    "NaN obs_clip": (_set_array("obs_clip", lambda x: x * np.nan), "'obs_clip'"),
    "negative obs_eps": (_set_array("obs_eps", lambda x: -x), "'obs_eps'"),
    "W_out missing": (_drop("W_out"), "missing arrays.*W_out"),
    "b_out missing": (_drop("b_out"), "missing arrays.*b_out"),
    "obs_mean missing": (_drop("obs_mean"), "missing arrays.*obs_mean"),
    "obs_var missing": (_drop("obs_var"), "missing arrays.*obs_var"),
    "obs_clip missing": (_drop("obs_clip"), "missing arrays.*obs_clip"),
    "obs_eps missing": (_drop("obs_eps"), "missing arrays.*obs_eps"),
    "all normalisation missing": (_drop("obs_mean", "obs_var", "obs_clip", "obs_eps"),
                                  "missing arrays.*obs_mean.*obs_var.*obs_clip.*obs_eps"),
    "extra array": (_extra, "unexpected arrays.*W_extra"),
    "W0 wrong input size": (_set_array("W0", lambda x: x[:, :14]), "'W0'.*15"),
    "W1 not chained": (_set_array("W1", lambda x: x[:, :60]), "'W1'.*64"),
    "b0 wrong length": (_set_array("b0", lambda x: x[:60]), "'b0'"),
    "4 outputs": (lambda a, m: ({**a, "W_out": np.vstack([a["W_out"], a["W_out"][:1]]),
                                 "b_out": np.append(a["b_out"], 0.0)}, m), "'W_out'.*3"),
    "W0 one-dimensional": (_set_array("W0", lambda x: x.ravel()), "'W0'"),
    "obs_var wrong size": (_set_array("obs_var", lambda x: x[:10]), "'obs_var'"),
    "obs_clip not a scalar": (_set_array("obs_clip", lambda x: np.array([10.0, 10.0])), "'obs_clip'"),
    "format": (_set_meta("format", "other/1"), "format"),
    "layout version": (_set_meta("obs_layout_version", 2), "observation layout 2"),
    "layout version not an int": (_set_meta("obs_layout_version", "1"), "obs_layout_version"),
    "obs_dim": (_set_meta("obs_dim", 14), "obs_dim"),
    "unknown action_mode": (_set_meta("action_mode", "torque"), "action_mode"),
    "control_dt zero": (_set_meta("control_dt", 0), "control_dt"),
    "control_dt a string": (_set_meta("control_dt", "0.02"), "control_dt"),
    "action_repeat zero": (_set_meta("action_repeat", 0), "action_repeat"),
    "residual not a bool": (_set_meta("residual", "yes"), "residual"),
    "negative residual_scale": (_set_meta("residual_scale", -1.0), "residual_scale"),
    "residual without scale": (lambda a, m: (a, {**m, "residual": True, "residual_scale": 0.0}), "residual_scale"),
    "meta missing": (lambda a, m: (a, None), "no 'meta'"),
}


@pytest.mark.parametrize("case", sorted(TAMPERED))
def test_tampered_file_refused(case, tmp_path):
    fn, pattern = TAMPERED[case]
    arrays, meta = fn(*_arrays())
    path = _write(tmp_path, arrays, meta)
    with pytest.raises(ValueError, match=pattern) as exc:
        NumpyPolicy.load(path)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize(
    "field,meta_value,config,pattern",
    [
        ("action_mode", "force", EnvConfig(), "action_mode is 'force' but the env's is 'velocity'"),
        ("control_dt", 0.05, EnvConfig(), "control_dt is 0.05 but the env's is 0.02"),
        ("action_mode", "velocity", EnvConfig(action_mode="force"), "'velocity' but the env's is 'force'"),
        ("control_dt", 0.02, EnvConfig(control_dt=0.01), "control_dt is 0.02 but the env's is 0.01"),
    ],
)
def test_metadata_checked_against_the_env(field, meta_value, config, pattern, tmp_path):
    arrays, meta = _arrays()
    meta[field] = meta_value
    path = _write(tmp_path, arrays, meta)
    NumpyPolicy.load(path)  # a well-formed file: without an env to compare with it loads
    with pytest.raises(ValueError, match=pattern):
        NumpyPolicy.load(path, config=config)
    with pytest.raises(ValueError, match=field):
        NumpyPolicy.load(path).check_compatible(config)


def test_not_a_zip_and_pickled_arrays_refused(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="not a policy file"):
        NumpyPolicy.load(str(bad))
    arrays, meta = _arrays()
    arrays["W0"] = np.array([object()] * 3, dtype=object)
    path = _write(tmp_path, arrays, meta, "obj.npz")
    with pytest.raises(ValueError, match="'W0'.*dtype object"):
        NumpyPolicy.load(path)


def _bomb(path, key, shape, chunk_bytes=None, member_bytes=None):
    """A policy file whose member ``key`` declares ``shape`` (float64) and holds zeros, deflated."""
    arrays, meta = _arrays()
    arrays.pop(key, None)
    honest = _write(path.parent, arrays, meta, "base.npz")
    with zipfile.ZipFile(honest, "a", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        with zf.open(f"{key}.npy", "w", force_zip64=True) as fh:
            npf.write_array_header_1_0(fh, {"descr": "<f8", "fortran_order": False, "shape": shape})
            left = member_bytes if member_bytes is not None else int(np.prod(shape)) * 8
            zeros = bytes(min(left, 1 << 22))
            while left > 0:
                fh.write(zeros[: min(left, len(zeros))])
                left -= len(zeros)
    os.replace(honest, path)
    return str(path)


def test_zip_bomb_refused_before_decompression(tmp_path):
    # 256 MB of zeros in a ~250 KB file: refused from the zip directory, nothing is decompressed
    path = _bomb(tmp_path / "bomb.npz", "W1", (4096, 8192))
    assert os.path.getsize(path) < 1_000_000 and 4096 * 8192 * 8 >= 4 * MAX_TOTAL_BYTES
    tracemalloc.start()
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="uncompressed bytes.*W1.npy.*cap"):
        NumpyPolicy.load(path)
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert elapsed < 1.0 and peak < 8 * 2**20, (elapsed, peak)


def test_lying_header_refused(tmp_path):
    # the .npy header declares 80 GB, the member holds 1 KB: refused from the header, nothing is allocated
    path = _bomb(tmp_path / "liar.npz", "W1", (100_000, 100_000), member_bytes=1024)
    with pytest.raises(ValueError, match="'W1' declares shape"):
        NumpyPolicy.load(path)
    # a header consistent with its member but still over the per-array bound
    path = _bomb(tmp_path / "big.npz", "W1", (64, 80_000))
    with pytest.raises(ValueError, match="W1"):
        NumpyPolicy.load(path)


def test_no_tampered_file_loads(tmp_path):
    """Every tampering above together: each is refused, none loads (the count is the contract)."""
    loaded = []
    for case, (fn, _) in TAMPERED.items():
        path = _write(tmp_path, *fn(*_arrays()), name=f"{len(loaded)}.npz")
        try:
            NumpyPolicy.load(path)
            loaded.append(case)
        except ValueError:
            pass
    assert loaded == []
