"""Each shipped policy still reaches its stated figure (agents/policies/README.md): a change to the env
that breaks a policy fails here. F1 under the realistic limits, the scenario's full 60 s, steady RMS over
the last third, through the evaluation path (``agents.evaluate.evaluate``); under a second each."""

from __future__ import annotations

import pytest

from agents.evaluate import evaluate

# controller -> stated F1@realistic steady RMS (m), agents/policies/README.md and the top-level README; the
# residual-safe policy, trained under the CBF filter, runs under it (docs/results/safety.md)
STATED = {"ppo": 0.0286, "ppo-f1": 0.0182, "residual": 0.000489, "residual-safe+cbf": 0.000449}
TOLERANCE = 0.10  # relative


@pytest.mark.parametrize("controller", sorted(STATED))
def test_shipped_policy_reaches_its_stated_f1_figure(controller):
    (row,) = evaluate([controller], ["F1"], [0], limits="realistic")
    assert row["duration_s"] == pytest.approx(60.0)
    assert not row["terminated_early"] and not row["collision"] and not row["formation_lost"], row
    stated = STATED[controller]
    assert row["steady_rms_m"] == pytest.approx(stated, rel=TOLERANCE), (controller, row["steady_rms_m"], stated)


def test_shipped_ppo_meets_the_target():
    (row,) = evaluate(["ppo"], ["F1"], [0], limits="realistic")
    assert row["steady_rms_m"] <= 0.10  # the target for the plain PPO follower


def test_shipped_ppo_f1_meets_the_from_scratch_target():
    """agents/recipes/ppo_f1.sh's seed-0 policy: issue 12's PPO-from-scratch target on F1 under the realistic
    limits (<= 0.05 m) on every perturbed start of the evaluation."""
    rows = evaluate(["ppo-f1"], ["F1"], [0, 1, 2], limits="realistic")
    assert all(not r["terminated_early"] for r in rows)
    assert max(r["steady_rms_m"] for r in rows) <= 0.05


def test_shipped_ppo_sensed_reads_the_estimate_and_holds_its_figures():
    """agents/recipes/ppo_sensed.sh's seed-0 policy, trained under scanner+acoustic on the leader estimate: it
    reads the estimate again under that sensing, and keeps its stated steady RMS on F1 and F4 (seed 0, 0.5 m
    start perturbation; docs/results/sensed/README.md: 0.145 and 0.380 m, the law 0.151 and 0.369 m)."""
    from agents.evaluate import make_controller
    from auvform_env.config import EnvConfig

    pol = make_controller("ppo-sensed", EnvConfig(sensing="scanner+acoustic"))
    assert pol.estimated and pol.trained_input == "estimated" and pol.layout.dim == 19
    rows = evaluate(["ppo-sensed"], ["F1", "F4"], [0], sensing="scanner+acoustic", init_noise=0.5)
    got = {r["scenario"]: r["steady_rms_m"] for r in rows if not r["terminated_early"]}
    assert got["F1"] == pytest.approx(0.145, rel=TOLERANCE) and got["F4"] == pytest.approx(0.380, rel=TOLERANCE)
