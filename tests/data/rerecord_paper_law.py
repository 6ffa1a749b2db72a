"""Re-record only the paper law's closed loops of the e66f757 fingerprint (its default integrator changed).

``python tests/data/rerecord_paper_law.py`` loads ``fingerprint_e66f757.npz``, replaces every
``cl/*/paper/*`` record by this checkout's run (``tests/fingerprint.py``'s closed-loop records with
the paper law, now integrated by default with the adaptive Dormand-Prince 5(4) step instead of RK4 at
1 ms) and writes ``fingerprint_e66f757_paper_adaptive.npz``. Every other record is copied unchanged.
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
SOURCE = HERE / "fingerprint_e66f757.npz"
TARGET = HERE / "fingerprint_e66f757_paper_adaptive.npz"


def paper_law_records() -> dict:
    from auvform_env.scenarios import SCENARIOS
    from baselines.closed_loop import simulate

    out = {}
    for name, s in SCENARIOS.items():
        for lim, rec in (("none", False), ("realistic", False), ("realistic", True)):
            tr = simulate(s, law="paper", limits=lim, record_dt=0.5, leader_recovery=rec)
            key = f"cl/{name}/paper/{lim}/{int(rec)}"
            out[key + "/state"] = np.concatenate([tr.poses, tr.velocities], -1)
            out[key + "/forces"] = tr.forces
            out[key + "/errors"] = tr.errors
    return out


def main():
    old = dict(np.load(SOURCE))
    new = paper_law_records()
    paper = sorted(k for k in old if k.startswith("cl/") and k.split("/")[2] == "paper")
    assert sorted(new) == paper, "the paper-law records of the source file and of this run differ in names"
    for k in paper:
        assert new[k].shape == old[k].shape, f"{k}: shape {new[k].shape} != {old[k].shape}"
    np.savez_compressed(TARGET, **{**old, **new})
    print(f"wrote {TARGET} ({len(paper)} of {len(old)} records re-recorded)")


if __name__ == "__main__":
    sys.path.insert(0, str(HERE.parent.parent))
    main()
