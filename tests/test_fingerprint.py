"""No change of behaviour with default options: closed loops and env rewards equal main e66f757's.

The reference file was written by ``python tests/fingerprint.py`` on e66f757, before the world's
code was reorganised (one packing of scenarios, compiled paths, batch.py split).
"""

import pathlib

import numpy as np
from fingerprint import records

REFERENCE = pathlib.Path(__file__).parent / "data" / "fingerprint_e66f757.npz"


def test_default_behaviour_equals_main_e66f757():
    ref = np.load(REFERENCE)
    now = records()
    assert sorted(now) == sorted(ref.files)
    bad = []
    for k in ref.files:
        a, b = now[k], ref[k]
        if a.shape != b.shape:
            bad.append(f"{k}: shape {a.shape} != {b.shape}")
            continue
        scale = np.nanmax(np.abs(b)) if np.isfinite(b).any() else 1.0
        same_nan = np.array_equal(np.isnan(a), np.isnan(b))
        err = np.nanmax(np.abs(a - b)) if np.isfinite(b).any() else 0.0
        if not same_nan or err > 1e-12 * max(scale, 1e-300):
            bad.append(f"{k}: max |diff| {err:.3g} (scale {scale:.3g})")
    assert not bad, f"{len(bad)} of {len(ref.files)} records differ:\n" + "\n".join(bad[:40])
