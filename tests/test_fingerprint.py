"""No change of behaviour with default options: closed loops and env rewards equal main e66f757's.

The reference file was written by ``python tests/fingerprint.py`` on e66f757, before the world's
code was reorganised (one packing of scenarios, compiled paths, batch.py split).

Re-recorded since, by design: the 126 ``cl/*/paper/*`` records (the paper law's closed loops, every
scenario x limits x leader recovery: state, forces, errors), because the paper law's default integrator
changed from RK4 at h = 1 ms to the adaptive Dormand-Prince 5(4) step (``baselines.closed_loop.DEFAULT_STEP``;
RK4 is first-order across its e_phi wraps, README "Integration accuracy"). They were replaced by
``tests/data/rerecord_paper_law.py`` into ``fingerprint_e66f757_paper_adaptive.npz``; the other 164 records
(the three-input law's closed loops and every env record) are e66f757's, copied bit for bit.
"""

import pathlib

import numpy as np
from fingerprint import records

REFERENCE = pathlib.Path(__file__).parent / "data" / "fingerprint_e66f757_paper_adaptive.npz"
ORIGINAL = pathlib.Path(__file__).parent / "data" / "fingerprint_e66f757.npz"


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


def test_only_the_paper_law_closed_loops_were_re_recorded():
    old, new = np.load(ORIGINAL), np.load(REFERENCE)
    assert sorted(old.files) == sorted(new.files)
    changed = sorted(k for k in old.files if not np.array_equal(old[k], new[k], equal_nan=True))
    paper = sorted(k for k in old.files if k.startswith("cl/") and k.split("/")[2] == "paper")
    assert changed == paper and len(paper) == 126
