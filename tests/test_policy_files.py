"""The strict policy loader: the shipped files load, and every tampered file is refused with a ValueError
naming the field (never a KeyError, never a silent fallback, never a large allocation); a policy runs only in
an env of its own observation layout, and under its training sensing unless a mismatch is allowed."""

from __future__ import annotations

import json
import os
import time
import tracemalloc
import zipfile

import numpy as np
import pytest
from numpy.lib import format as npf

from agents.policy import FORMAT, MAX_TOTAL_BYTES, NumpyPolicy
from agents.sensing_options import to_json
from auvform_env.config import EnvConfig
from auvform_env.perceive import ObsLayout
from auvform_env.sensing import SensingSpec

V1 = dict(obs_layout=1)  # the shipped policies' env: the 15 floats of release 0.1

# the ppo and residual policies shipped in sessions 1-10, kept as fixtures of a file that predates layout 2
DATA = os.path.join(os.path.dirname(__file__), "data")
SHIPPED = [os.path.join(DATA, f) for f in ("layout1_ppo_velocity.npz", "layout1_residual_velocity.npz")]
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
    """Files that predate layout 2 (no n_neighbours, no sensing; the ppo and residual shipped until session 10):
    layout 1, trained under ideal sensing."""
    _, meta = _arrays(path)
    assert "n_neighbours" not in meta and "sensing" not in meta and meta["obs_layout_version"] == 1
    pol = NumpyPolicy.load(path, config=EnvConfig(**V1))
    assert [w.shape for w, _ in pol.weights] == [(64, 15), (64, 64)]
    assert pol.layout == ObsLayout(1, 0) and pol.layout.dim == 15 and pol.sensing == SensingSpec()
    pol.check_compatible(EnvConfig(limits="none", **V1))
    a = pol.act(np.zeros((2, 15), np.float32))
    assert a.shape == (2, 3) and np.all(np.isfinite(a))
    with pytest.raises(ValueError, match=r"takes observations of layout 1 \(15 floats\), got shape \(2, 37\)"):
        pol.act(np.zeros((2, 37), np.float32))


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
    "layout version": (_set_meta("obs_layout_version", 2), "obs_dim is 15, but observation layout 2 with 0 neighbours"),
    "unknown layout version": (_set_meta("obs_layout_version", 3), "obs_layout_version is 3, an unknown observation"),
    "neighbours on layout 1": (_set_meta("n_neighbours", 3), "n_neighbours is 3, but observation layout 1 has no"),
    "negative neighbours": (_set_meta("n_neighbours", -1), "n_neighbours must be an int in"),
    "neighbours not an int": (_set_meta("n_neighbours", 3.0), "n_neighbours must be an int in"),
    "obs_names of another layout": (_set_meta("obs_names", ["e_x"] * 15),
                                    "obs_names do not match observation layout 1"),
    "unknown sensing mode": (_set_meta("sensing", "sonar"), "meta sensing: .*sonar"),
    "sensing not a record": (_set_meta("sensing", 3), "meta sensing must be one of"),
    "bad sensing parameter": (_set_meta("sensing", {"mode": "scanner", "scanner": {"rate_hz": -5.0}}),
                              "meta sensing: .*rate_hz"),
    "unknown sensing field": (_set_meta("sensing", {"mode": "acoustic", "acoustic": {"delay": 1.0}}),
                              "meta sensing: .*delay"),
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
        ("action_mode", "force", EnvConfig(**V1), "action_mode is 'force' but the env's is 'velocity'"),
        ("control_dt", 0.05, EnvConfig(**V1), "control_dt is 0.05 but the env's is 0.02"),
        ("action_mode", "velocity", EnvConfig(action_mode="force", **V1), "'velocity' but the env's is 'force'"),
        ("control_dt", 0.02, EnvConfig(control_dt=0.01, **V1), "control_dt is 0.02 but the env's is 0.01"),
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


# ----------------------------------------------------------------------------- layouts and sensing


def _synthetic(tmp_path, layout, sensing="ideal", name="syn.npz"):
    """A well-formed policy file for ``layout`` trained under ``sensing`` (random weights)."""
    rng = np.random.default_rng(0)
    d = layout.dim
    arrays = {"W0": rng.normal(0, 0.3, (16, d)), "b0": np.zeros(16), "W_out": rng.normal(0, 0.3, (3, 16)),
              "b_out": np.zeros(3), "obs_mean": np.zeros(d), "obs_var": np.ones(d), "obs_clip": np.array(10.0),
              "obs_eps": np.array(1e-8)}  # fmt: skip
    meta = {"format": FORMAT, **layout.describe(), "sensing": to_json(SensingSpec.from_options(sensing)),
            "action_mode": "velocity", "control_dt": 0.02, "activations": ["Tanh"]}  # fmt: skip
    return _write(tmp_path, arrays, meta, name)


def _one_line(exc):
    assert "\n" not in str(exc.value)
    return str(exc.value)


def test_layout_mismatch_refused_naming_both_and_the_fix(tmp_path):
    with pytest.raises(ValueError) as exc:  # a layout-1 file (the PPO of sessions 1-10) on the default layout-2 env
        NumpyPolicy.load(PPO, config=EnvConfig())
    msg = _one_line(exc)
    assert "reads observation layout 1 (15 floats) but the env's is layout 2 with 3 neighbours (37 floats)" in msg
    assert "build the env with obs_layout=1" in msg and "retrain" in msg
    k3 = _synthetic(tmp_path, ObsLayout(2, 3))
    with pytest.raises(ValueError) as exc:  # K = 3 on a K = 8 env
        NumpyPolicy.load(k3, config=EnvConfig(n_neighbours=8))
    msg = _one_line(exc)
    assert "layout 2 with 3 neighbours (37 floats) but the env's is layout 2 with 8 neighbours (67 floats)" in msg
    assert "obs_layout=2, n_neighbours=3" in msg
    with pytest.raises(ValueError, match="the env's is layout 1 \\(15 floats\\)"):
        NumpyPolicy.load(k3, config=EnvConfig(obs_layout=1))
    pol = NumpyPolicy.load(k3, config=EnvConfig(n_neighbours=3))
    assert pol.layout == ObsLayout(2, 3) and pol.act(np.zeros((4, 37), np.float32)).shape == (4, 3)
    with pytest.raises(ValueError, match="37 floats"):
        pol.act(np.zeros((4, 67), np.float32))


def test_sensing_mismatch_refused_unless_allowed(tmp_path):
    ideal = _synthetic(tmp_path, ObsLayout(2, 3), "ideal", "ideal.npz")
    with pytest.raises(ValueError) as exc:
        NumpyPolicy.load(ideal, config=EnvConfig(sensing="scanner"))
    msg = _one_line(exc)
    assert "trained under sensing ideal but the env's sensing is scanner" in msg
    assert "allow_sensing_mismatch=True" in msg
    pol = NumpyPolicy.load(ideal, config=EnvConfig(sensing="scanner"), allow_sensing_mismatch=True)
    assert pol.sensing.mode == "ideal" and pol.config.sensing.mode == "scanner"
    # parameters count where the mode uses them ...
    scanner = _synthetic(tmp_path, ObsLayout(2, 3), "scanner", "scanner.npz")
    noisy = EnvConfig(sensing={"mode": "scanner", "scanner": {"sigma_range_m": 0.2}})
    with pytest.raises(
        ValueError, match=r"sensing scanner but the env's sensing is scanner \(scanner.sigma_range_m=0.2\)"
    ):
        NumpyPolicy.load(scanner, config=noisy)
    NumpyPolicy.load(scanner, config=EnvConfig(sensing="scanner"))
    # ... and only there (ideal ignores the modem's parameters; the neighbour count is the layout's)
    NumpyPolicy.load(ideal, config=EnvConfig(sensing={"mode": "ideal", "acoustic": {"loss": 0.3}}))
    k1 = _synthetic(tmp_path, ObsLayout(2, 1), "scanner", "k1.npz")
    NumpyPolicy.load(k1, config=EnvConfig(sensing="scanner", n_neighbours=1))


def test_sensing_record_round_trips(tmp_path):
    spec = SensingSpec.from_options({"mode": "scanner+acoustic", "scanner": {"rate_hz": 2.0},
                                     "acoustic": {"burst": True, "loss": 0.2, "latency_s": 1.5}})  # fmt: skip
    path = _synthetic(tmp_path, ObsLayout(2, 3), spec)
    _, meta = _arrays(path)
    assert meta["sensing"]["acoustic"]["burst"]["p_good_to_bad"] == pytest.approx(0.2 * 0.2 / 0.3)
    pol = NumpyPolicy.load(path)
    assert pol.sensing == SensingSpec.from_options(meta["sensing"])
    assert pol.sensing.acoustic == spec.acoustic and pol.sensing.scanner.rate_hz == 2.0
    NumpyPolicy.load(path, config=EnvConfig(sensing=spec))  # the same sensing: no mismatch


def test_residual_baseline_follows_the_env_it_is_bound_to():
    res = SHIPPED[1]
    pol = NumpyPolicy.load(res)
    assert pol.residual and pol._baseline.config.layout == ObsLayout(1, 0)
    assert pol._baseline.config.sensing.mode == "ideal"
    env = EnvConfig(sensing="acoustic", **V1)
    pol = NumpyPolicy.load(res, config=env, allow_sensing_mismatch=True)
    assert pol._baseline.config is env  # the Lyapunov part knows what the env measures
    a = pol.act(np.zeros((3, 15), np.float32))
    assert a.shape == (3, 3) and np.all(np.isfinite(a))
