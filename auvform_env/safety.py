"""A control-barrier-function safety filter on every follower's velocity command (option ``safety_filter="cbf"``).

After Wang, Ames & Egerstedt, "Safety barrier certificates for collision-free multirobot systems" (IEEE T-RO
33(3), 2017): each follower i minimally changes its commanded surge and sway so that, for every vehicle j it
perceives (:mod:`auvform_env.perceive`, the leader included when sensed), the barrier

    h_ij = |d|^2 - D^2,   d = p_j - p_i (reference points),   D = safety_radius + margin_m

stays non-negative (the filter perceives every other vehicle, through the same sensing as the policy; the
observation's neighbour block holds the K nearest of them). Written for the velocity-command interface of
Eq. 16: under a held command V_c (V_c' = 0) Eq. 16 with the nominal model makes the body velocities obey nu' = K
(V_c - nu) (Eq. 17), so
the command reaches the position only through the velocity loop and h has **relative degree 2** in V_c
(relative degree 1 would treat the command as the velocity, ignoring the 1/K = 0.1 s lag, i.e. ~0.2 m of
travel at the closing speeds seen here: as large as the safety radius). The exponential / higher-order CBF
condition (Nguyen & Sreenath 2016; Xiao & Belta 2019) with rates alpha1, alpha2,

    h'' + (alpha1 + alpha2) h' + alpha1 alpha2 h >= 0,

with h' = 2 d.w (w = p_j' - p_i', the neighbour block's relative velocity) and, in the follower's frame,
h'' = 2 |w|^2 + 2 d.(a_j - a_i), a_i = nu' + r (-v, u) = K (V_c - nu) + r (-v, u), is linear in (u_c, v_c):

    2 K1 d_x u_c + 2 K2 d_y v_c <= 2|w|^2 + 2 d.a_j + 2 (K1 d_x u + K2 d_y v) + 2 r (d_x v - d_y u)
                                   - 2 |d| a_nb + (alpha1 + alpha2) h' + alpha1 alpha2 h,

where a_j is the neighbour's acceleration: for the leader (which brakes hard after its start transient, e.g.
3.5 -> 1.2 m/s within 0.3 s on F2-five) the difference of its perceived velocity over the last period when the
neighbour block is current (ideal and acoustic sensing); the rest, and every a_j of another follower or under
the scanner, enters through the bound a_nb (``neighbour_accel``, d.a_j >= -|d| a_nb).

Under the scanner alpha2 is ``alpha2_scanner`` (20 1/s; 10 until session 16, see :class:`CBFParams`) instead,
and the rows' alpha1 between followers is ``alpha1_scanner`` (2 1/s; the leader's row, and every row of a
follower whose authority is estimated low, keep alpha1, see :class:`CBFParams`).
There the neighbour block is refreshed once per scan (5 Hz: the tracks of
:func:`auvform_env.perceive.track_update`, predicted between scans), and a scan can reveal at once what went
unseen over the last period, e.g. the leader's 3.5 -> 1.2 m/s brake, seen 0.2-0.4 s late as a closing speed of
~2 m/s at ~1 m: the velocity-level condition psi_1 = h' + alpha1 h >= 0 is then
found violated, and the second-order condition psi_1' + alpha2 psi_1 >= 0 restores it at the rate alpha2.
At 2 1/s that takes ~0.5 s, 2.5 scans, in which the vehicles close by ~1 m, more than the gap (F2-five@realistic
seeds 0, 2, 5 collided so); at 10 1/s, within half a scan period. 10 1/s is the velocity loop's K (Eq. 16), the
fastest the relative-degree-2 model nu' = K (V_c - nu) can follow. A larger margin (0.5 m) alone did not help; a
larger bound a_nb does, but only by holding every vehicle away from every other one even at rest (the
condition then reads alpha1 alpha2 (|d|^2 - D^2) >= 2 |d| a_nb: a_nb = 2 m/s^2 keeps them 2.2 m apart, more
than the slot spacing of most formations, and the formation errors grow to metres), whereas the larger
alpha2 lets them closer at rest (0.63 m against 0.77 m) and cuts the filter's activity under the scanner by
about a third. Ideal and acoustic sensing keep alpha2 (their neighbour block is current at every step; their
results are unchanged). "Under the scanner": modes "scanner" and "scanner+acoustic".

Under ideal and acoustic sensing the rate of the second condition is asymmetric: alpha2 while psi_1 >= 0 and
``alpha2_recover`` (10 1/s) once psi_1 < 0, i.e. the extended class-K function alpha(psi_1) = alpha2 psi_1
for psi_1 >= 0, alpha2_recover psi_1 below (continuous and strictly increasing, which is all the HOCBF argument
needs; it need not be odd). Where the velocity-level condition holds, nothing changes (the same sum, bit for
bit); where a vehicle is already closing faster than alpha1 h / |h'| allows, e.g. the unfiltered leader spinning
at ~3 rad/s after a stop-and-turn and closing on a follower at 2.5 m/s from 2.3 m (random-6 seed 9, 0.2997 m
with one rate), the filter restores the condition within about 0.1 s instead of 0.5 s. A symmetric alpha2 = 10
also removes that collision but lets vehicles closer at rest and loses the formation on uncertainty@realistic
(10/10 seeds, docs/results/safety.md); the asymmetric rate keeps every converged cell's steady RMS.
**Backup** (``backup_horizon_s``, 0.6 s; 0 turns it off). The QP looks one barrier derivative ahead and leaves
the yaw rate alone, so against a much faster vehicle it sends the follower straight away along the barrier's
gradient, where it is caught: on F3-2 without limits the leader's start transient (10.3 m/s within 0.08 s)
ran into follower 1 so in 3 of 10 perturbed starts, although a constant command (full reverse, full sway, full
turn rate: letting the leader pass beside it) keeps 0.41-0.99 m in each of them. So when the filter acts while
some vehicle closes faster than the velocity-level condition psi_1 >= 0 allows, or the QP has no feasible point,
or the follower's authority is estimated low (below), it also predicts the clearance its command keeps over the
horizon: the follower holding it under the nominal velocity loop nu' = K (V_c - nu) (Eq. 17, yaw included) and
Eq. 1, every perceived vehicle at its perceived velocity and (for the leader under ideal and acoustic sensing)
acceleration, Euler steps of 20 ms (the heading rotated by a Taylor step, no transcendental call). If that
clearance is not above the safety radius, the follower takes instead the command of the largest predicted
clearance among 27 candidates: surge and sway at the box's lower edge, zero (clipped into the box) or upper
edge, times the yaw rate at -max, 0 or +max (`backup_command`). It is a gatekeeper in the sense of backup-set
safety filters (Gurriet et al., "Scalable safety-critical control of robotic systems", 2020; Chen, Jankovic,
Santillo & Ames, "Backup control barrier functions", 2021), with a fixed finite set of backups instead of one
backup policy. Where the QP's command is predicted to clear, the result is the QP's, bit for bit.

The prediction's model is nominal unless the plant is found not to be (``adapt_authority``: "scanner", the
default, estimates it under the scanner modes; "always"; "never"). On uncertainty@realistic the masses are 16
times the nominal ones for 15 <= t < 30 s; Eq. 16's force (nominal masses) then gives about 1/16 of the
acceleration asked for, and under the scanner a follower drifting at ~2 m/s into the leader behind it braked at
full thrust from 1.3 m and still hit it (seed 9, 29.3 s): it needed ~1.4 m. The filter therefore estimates each
follower's acceleration authority theta from its own response, which it measures exactly: after each period the
mean surge/sway acceleration (nu - nu_prev) / dt projected on the nominal plant's (Eq. 2) under the thrust
applied at the period's start, clipped to [0.02, 1] and low-passed (gain 0.2 per period), updated only when that
predicted acceleration is at least 0.5 m/s^2. Below theta = 0.5 the backup predicts with theta K for K and over
a horizon of backup_horizon_s / theta (at most 3 s), so it sees the longer braking and acts earlier; at or above
0.5 (on the nominal plant theta stays near 0.9, the mean over a period of the loop's decaying response) the
prediction is the nominal one, bit for bit. The QP's rows keep the nominal model: with theta in them (tried) the
rows lose their command dependence at theta ~ 0.03, the QP turns infeasible early and its minimax point brakes no
better (2 scanner collisions instead of 1, docs/results/safety.md). Ideal and acoustic sensing need no estimate
(no collision left there), so the default leaves their results as they are.

**Deadlock** (``detour_after_s``, 1 s; 0 turns it off). The QP keeps only the part of the nominal command
that the barrier allows, so where a follower's nominal velocity *relative to* another vehicle points straight
into it the filtered relative velocity is zero and the follower stops for good behind it: a CBF-QP deadlock,
noted by Wang, Ames & Egerstedt (2017) and characterised by Grover, Liu & Sycara ("Deadlock analysis and
resolution for multi-robot systems", WAFR 2020; "The before, during, and after of multi-robot deadlock", 2022)
as a force equilibrium on the boundary of the safe set. It is what held F2-3@none at 2.8 m in 7 of 10 seeds
(a follower behind the one in its way), F2-five@none seeds 2 and 6 (a slot behind the leader) and random-6 seeds
0 and 3 (a slot beyond the leader), and F2-3@realistic at 0.27 m: the filtered law's only unconverged cells of
the safety table but F2-2@none (session 9). So a follower that the filter acts on while its relative speed to
the vehicle of the most-violated row stays below ``detour_speed`` (0.2 m/s) for ``detour_after_s`` goes round that
vehicle: its nominal velocity relative to the vehicle keeps its magnitude but turns to the barrier's tangent,
on the right-hand side (the mariner's rule: two vessels meeting head on both turn to starboard, COLREGs rule 14,
so two followers stalled against each other pass port to port), and the QP then filters that command as any
other. The detour ends when the follower's own nominal command no longer violates that vehicle's row (it has
come round far enough to see its slot past it), when the vehicle leaves the perceived set, or when the filter
stops acting; after ``detour_max_s`` (10 s) it ends too and the next one goes round the other side. It acts
only on a stalled follower: a run in which no follower stays stalled for detour_after_s is the same as without
it, bit for bit.

**Leader by message** (``leader_messages``: "acoustic", the default, or "never"). Under ``sensing="acoustic"``
alone the leader is not perceived: it is known only by its last modem message (pose and body twist at the send
time, aged tau = msg_age, 1-3 s and more after a loss; :mod:`auvform_env.sensing`). The filter then adds it as
one more row, predicted from the message to the present (``msg_model``):

- ``"autopilot"`` (the default since session 14): the message holds the leader's whole state, and the leader's
  autopilot reads only that state and its path, which every vehicle carries with the mission (as for the launch
  plan, below). So the leader is flown on from the message under its autopilot on the nominal mission, with the
  env's world step (:class:`auvform_env.launch.LeaderShadows`, one shadow per message still read, up to four). With
  no disturbance, current or parameter change the row is the leader to rounding at any age; with them it is off
  by the leader's own tracking error about its path, which its autopilot bounds (0.16 m under `current`'s 0.3
  m/s), and by a disturbance window's push (up to 3.6 m on `disturbance@realistic`, revealed by the next
  message). A follower whose message has no shadow left (four other messages read at once) falls back to
  the twist.
- ``"twist"`` (sessions 11-13): dead-reckoned under the message's constant twist (the arc of
  :func:`~auvform_env.dynamics.twist_arc`, as the law's estimator does). Its miss grows with the age as the
  leader turns: 3-4 m at 4.4 s on F2-3, where the filtered law was hit after the corner.

The acceleration is the predicted twist's centripetal one. The row's distance grows with the age, since the
leader may have done what the prediction does not know: D_L = D + min(0.5 a tau^2, msg_margin_max_m), the
distance by which a vehicle accelerating at a leaves its predicted track in tau. The acceleration a is what
the messages themselves reveal: at each new message the previous one's prediction misses the new one by e over
the T between their send times, an unmodelled 2 e / T^2; a = max(msg_accel, msg_accel_gain x that). Under
"autopilot" e is the distance between the two messages' shadows, both flown to the present (what the follower
holds); under "twist", between the new position and the old message's reckoning to the new send time. Where the
prediction is exact (every path under "autopilot" without disturbance; the circle under "twist") the row keeps
D; where it is not (a disturbance window; the sine path under "twist": e ~ 2 m at tau = 2.8 s) the follower
keeps away as far as the information demands. The row's h = |d|^2 - D_L^2 has h' = 2 d.w - 2 D_L D_L' and
h'' = 2 |w|^2 + 2 d.(a_j - a_i) - 2 (D_L'^2 + D_L D_L'') (D_L' = a tau, D_L'' = a below the cap, 0 at it): the
follower moves off before the growing distance reaches it. A new message resets tau, and D_L falls. Under the
scanner modes the leader is perceived like any other vehicle and the row is not added.

**Launch plan** (``launch_plan_s``, 3 s; 0 turns it off). Under the scanner and acoustic modes nothing sensed
says the leader has started until its second scan (0.2 s at 5 Hz; a track needs two for a velocity) or a message
sent after the start arrives (about 3 s: sent at 2 s, delayed ~1 s), and its start transient is the fastest
motion of an episode: without limits its autopilot takes it to 10.3 m/s within 0.08 s on F3-2, across follower
1's start; under the scanner 3 of 10 perturbed starts collided (seed 4 at 0.18 s, before the second scan; seeds
3 and 5 with a best constant command 0.03-0.05 m clear from the second scan on), under acoustic sensing 7-8 of
10. But the leader's first seconds are known before the launch: every vehicle carries the mission (the leader's
launch pose, its path, its autopilot, Eqs. 3-10 and 16), and :mod:`auvform_env.launch` integrates the leader
alone from them, nominal plant, no disturbance or current (what cannot be known in advance). For the first
``launch_plan_s`` (under "acoustic" alone, until a message sent after the start has arrived, within twice that)
the leader's row is the plan's: its position, velocity and acceleration (clipped as an estimated one) at the
period, with the ideal sensing's distance D and rates (the plan is not a noisy scan), in place of the scanned
leader or the dead-reckoned message. Its backup prediction follows the plan's positions over the horizon
instead of extrapolating the acceleration (which, in a start transient braking at ~25 m/s^2, predicts the
leader reversing into the follower), and keeps a command only if it clears D, not just the safety radius. And
while the planned leader closes faster than psi_1 >= 0 allows, the backup checks the command even where the QP's
rows hold: there the second-order condition holds because 2 |w|^2 is large (the leader sweeping past at 10 m/s),
and the nominal command drove follower 1 into it (F3-2@none seed 4, 0.18 s). The plan is the leader's true
trajectory to rounding where the scenario has no current (the disturbance and parameter windows of Section 6
and of the random family begin after it), and drifts 0.05 / 0.16 m within 3.6 s under the 0.3 m/s current of
`current` (none / realistic limits; random-6 seed 0, at most 0.2 m/s: 0.035 m), inside the margin
(``tests/test_launch_plan.py``). Ideal sensing has no plan: its results are unchanged, bit for
bit.

Each follower takes the whole of every constraint (it does not assume its neighbours filter too, so the leader
and unfiltered vehicles are covered). The QP leaves the yaw-rate command alone (it does not appear at this
order); only a backup sets it.

Box constraints: the action box, the velocity limits and the **force limits**: with nu' = K (V_c - nu), Eq. 16's
force m11 (K1 (u_c - u) - g_u) (g the unforced Eq. 2 acceleration) stays within +-F_u iff u_c lies in
[u + (g_u - F_u/m11)/K1, u + (g_u + F_u/m11)/K1] (likewise sway), so a filtered command is one the thrusters
can deliver and the linear model above holds.

The QP, per follower, in normalised action units x = (u_c / s_u, v_c / s_v):

    min |x - x_nom|^2   s.t.  A x <= b (one row per perceived vehicle),  lo <= x <= hi.

Solver, chosen by measurement (``benchmarks/bench_safety.py``): two variables and at most K + 4 rows, so the
minimiser lies at x_nom, on one constraint line (a projection) or at the intersection of two (KKT in 2-D); the
compiled solve enumerates those candidates and keeps the feasible one of least cost, which is exact, needs no
iterations or tolerances, and costs 1.5 us per call from Python (dispatch included; less inside the kernel). A
well-kept package (quadprog, Goldfarb-Idnani) solves the same QP in 22 us per call from Python (measured, K = 3),
i.e. ~110 ms per step at B = 1024, N = 5 if every follower were filtered: ~40x the whole env step; it is the
reference the tests check the compiled solve against. When the box and the barrier rows admit no common point
(a vehicle that cannot brake in time), the filter returns the box point of least worst violation (the small LP
:func:`minimax_box`, by its vertices; then
the nearest to the nominal command) and flags it (``infeasible``).

When the nominal command satisfies every row, the filter is a no-op: the command is returned unchanged, bit for
bit. ``info["filter_active"]`` and ``info["filter_correction"]`` (|V_c - V_c,nom| over surge and sway, m/s; a
backup's yaw-rate change is not in it) report the interventions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from . import validate as V
from ._jit import get_num_threads, inlined, jitable, kernel, parallel_kernel, prange, renamed
from .dynamics import body_accel, twist_arc
from .perceive import NB0, NBW

SAFETY_FILTERS = ("none", "cbf")
ADAPT_AUTHORITY = ("never", "scanner", "always")
LEADER_MESSAGES = ("never", "acoustic")
MSG_MODELS = ("autopilot", "twist")
AUTH_EXCITE = 0.5  # m/s^2: the least predicted acceleration that updates the authority estimate
AUTH_GAIN = 0.2  # the estimate's update per period (time constant ~0.1 s at 50 Hz)
AUTH_MIN = 0.02
AUTH_DETECT = 0.5  # below this estimate the backup predicts with it; above, with the nominal model (exactly)
PARALLEL_MIN_ENVS = 64
MAX_ROWS = 72  # K <= 64 neighbours + 4 box rows (+ slack)
FEAS_TOL = 1e-9  # a candidate is feasible when every row holds within this (normalised units)
ACCEL_CLIP = 30.0  # m/s^2: bound on an estimated neighbour acceleration (3x what the force limits allow)


@dataclass(frozen=True)
class CBFParams:
    """Parameters of the CBF filter (module docstring).

    margin_m (m): D = safety_radius + margin_m is the distance the barrier keeps: 0.3 m, so D = 0.6 m with the
        default 0.3 m safety radius; it absorbs the zero-order hold (20 ms at up to ~3 m/s closing speed:
        <= 6 cm per period) and model error. The random family keeps its slots this far apart.
    detour_after_s (s), detour_speed (m/s), detour_max_s (s): the deadlock rule (module docstring, "Deadlock"): a
        follower stalled (relative speed below detour_speed to the vehicle of its most-violated row, the filter
        acting) for detour_after_s goes round that vehicle, right-hand side first, for at most detour_max_s.
        1 s, 0.2 m/s, 10 s; detour_after_s = 0 turns it off. Measured (session 10, lyapunov-3in+cbf, seeds 0-9):
        0.5 s and 1 s resolve the deadlocks of F2-3@none, F2-five@none and random-6 alike; 1 s, the longer wait,
        was taken and the whole safety table re-run with it (docs/results/safety.md). detour_speed and
        detour_max_s were not tuned.
    margin_scanner_m (m): the margin under the scanner modes: 0.5 m (D = 0.8 m). It adds the scanner's range
        noise (0.05 m + 1 %: 1 sigma ~0.07 m at 2 m) and the tracks' lag between 5 Hz scans (up to 0.2 s at
        ~1 m/s closing), and it is what removed the last scanner collision (uncertainty@realistic, where a
        follower under 16x masses needs ~1.4 m to brake: seeds 6 and 9 collided at 0.3 m, none at 0.5 m;
        docs/results/safety.md). The slots of the random family keep margin_m, so its draws do not depend on
        the sensing.
    alpha1, alpha2 (1/s): the class-K rates. alpha1 = 1 lets a neighbour at distance d close in at most
        alpha1 (d^2 - D^2) / (2 d) (0.9 m/s at 2 m, 0.3 m/s at 1 m); alpha2 = 4 is the rate at which that
        velocity-level condition is restored, below the velocity loop's K = 10 1/s so that the second
        derivative model (nu' = K (V_c - nu)) is the one that matters. Chosen by measurement (session 9, ideal
        sensing, the safety table: every Section 6 scenario x {none, realistic} x seeds 0-9, random-3, random-6;
        docs/results/safety.md): at 2 (the earlier default) six followers on a ring 1.5 m apart (random-6 seed 5)
        cycle metres from their slots under the filter; 3 and 4 hold them (ppo-f1+cbf on random-6, seeds 0-29:
        0.19 m at 2, 0.12 m at 3 and 4), 4 also lowers F2-3 and random-6 for the law and moves no other cell by
        more than 3 % (F2-five@none 0.654 -> 0.636 m); at 5, 6 and 10 uncertainty@realistic loses the formation
        in 10 of 10 seeds (the 16x-mass followers are let close, then cannot brake) and F2-3@realistic grows 3x.
        Under the scanner modes alpha2_scanner applies instead.
    neighbour_accel (m/s^2): the bound a_nb on a perceived vehicle's acceleration (its controller is not
        known): 0.3 m/s^2, the order of the leader's turning accelerations on the paper's paths (u_d r_d).
    alpha2_scanner (1/s): alpha2 under the scanner (module docstring): 20 1/s, so that a violation of the
        velocity-level condition revealed by a scan is restored within a quarter of a scan period. It was 10 1/s
        (the velocity loop's K) until session 16, which acted on commands rather than on approaches: the
        scanner's noisy tracks make the law's and the residual's commands jump, V_c - nu ~2 m/s along d
        (median over the violated rows of F4@none seed 0), and the row bounds the acceleration K (V_c - nu)
        toward a vehicle by about (alpha1 alpha2 h + (alpha1 + alpha2) h') / (2 K |d|), which such a jump
        exceeds with the vehicle 2-4 m away. At 10 1/s the filter acted on 50 % of F4's follower-steps, where
        no two vehicles come closer than 1.67 m, and cost the residual 8 % of steady RMS. Measured
        (residual+cbf under the scanner, seeds 0-9, docs/results/targets/README.md, session 16): at 20 1/s
        F4 +4.6 / +4.2 % over the law (none / realistic limits; +8.2 / +7.3 % at 10), uncertainty@realistic
        closest 0.47 m; at 40 1/s +4.0 / +3.9 %, closest 0.38 m; at 80 1/s uncertainty@realistic collides: the
        filter acts once per period dt, and psi_1[k+1] >= (1 - alpha2 dt) psi_1[k] keeps psi_1 >= 0 only for
        alpha2 dt <= 1 (1.6 at 80 1/s). 20 1/s keeps alpha2 dt = 0.4.
    alpha1_scanner (1/s): alpha1 in the second-order rows between followers under the scanner, k1 = alpha1_scanner +
        alpha2_scanner and k0 = alpha1_scanner alpha2_scanner, i.e. psi_1 = h' + alpha1_scanner h: 2 1/s (session
        17). The leader's row keeps alpha1 (k1 = alpha1 + alpha2_scanner): both followers of a pair run the filter
        and each brakes for the other, whereas the leader flies its path and does not yield, so against it the
        follower alone must absorb the approach. A follower whose acceleration authority is estimated low (below
        AUTH_DETECT, "Backup" in the module docstring: on uncertainty@realistic inside the heavier masses' window)
        keeps alpha1 in every row: it brakes slower than the faster rate presumes. The trigger of the backup's check
        (a vehicle "closing": h' + alpha1 h < 0) keeps alpha1 whatever this is. A command's jump crosses a row by
        more than about k0 h / (2 K |d|) (alpha2_scanner, above), so 2 1/s doubles that room without raising alpha2
        dt. Measured (residual+cbf, seeds 0-9, docs/results/targets/README.md, sessions 16-17): at 1 1/s in every
        row (session 16's default) F5 stays +23.4 / +19.5 % over the law under the scanner (none / realistic
        limits); at 2 1/s in every row it is +3.8 / +4.1 %, but under scanner+acoustic the leader, braked to rest by
        the disturbance window and accelerating again to 3.6 m/s, runs into a follower in 4 of 10 seeds of
        disturbance@realistic (0 at 1 1/s); at 2 1/s between followers only, F5 is +3.1 / +2.1 % (scanner) and +2.7
        / -0.9 % (scanner+acoustic), and that cell keeps 0.69 m; the filtered law under the scanner keeps 0
        collisions in its 300 episodes (without the low-authority rule: 2 of 10 seeds of uncertainty@realistic).
    alpha2_recover (1/s): the rate under ideal and acoustic sensing once psi_1 = h' + alpha1 h < 0 (module
        docstring): 10 1/s, the velocity loop's K; alpha2_recover = alpha2 gives one rate.
    backup_horizon_s (s): how far the filter predicts the clearance its command keeps, and searches the backup
        commands when that is too small (module docstring, "Backup"): 0.6 s, twice the time in which the fastest
        approach seen (the leader's start transient) closes its distance; 0 turns the backup off.
    adapt_authority: where the backup's prediction uses the estimated acceleration authority of the follower
        (module docstring, "Backup"): "scanner" (default: the scanner modes), "always" or "never".
    leader_messages, msg_accel (m/s^2), msg_accel_gain, msg_margin_max_m (m): the leader dead-reckoned from its
        last message under ``sensing="acoustic"`` (module docstring, "Leader by message"): "acoustic" (default)
        adds it, "never" leaves the leader out as before; its margin 0.5 a tau^2 up to msg_margin_max_m, a the
        larger of msg_accel and msg_accel_gain times the acceleration the last message revealed.
    msg_model: how the leader is predicted from its message to the present (module docstring, "Leader by
        message"): "autopilot" (default, session 14) flies it on under its autopilot on the nominal mission
        (:class:`auvform_env.launch.LeaderShadows`); "twist" dead-reckons the message's constant twist
        (sessions 11-13).
    launch_plan_s (s): how long the leader's row is its launch plan under the scanner and acoustic modes
        (module docstring, "Launch plan"; :mod:`auvform_env.launch`): 3 s, about when the first message sent
        after the start arrives (sent at 2 s, delayed ~1 s); with the leader by message, until such a message
        has arrived, within 2 launch_plan_s. 0 turns it off. Not used under ideal sensing. Chosen for the
        start transient (0.2-2.2 s on F3-2 and random-3/6), not tuned.
    """

    margin_m: float = 0.3
    alpha1: float = 1.0
    alpha2: float = 4.0
    neighbour_accel: float = 0.3
    alpha2_scanner: float = 20.0
    alpha1_scanner: float = 2.0
    alpha2_recover: float = 10.0
    backup_horizon_s: float = 0.6
    adapt_authority: str = "scanner"
    margin_scanner_m: float = 0.5
    detour_after_s: float = 1.0
    detour_speed: float = 0.2
    detour_max_s: float = 10.0
    leader_messages: str = "acoustic"
    msg_accel: float = 0.0
    msg_accel_gain: float = 1.5
    msg_margin_max_m: float = 2.5
    msg_model: str = "autopilot"
    launch_plan_s: float = 3.0

    def __post_init__(self):
        V.number(self, "margin_m", lo=0.0, hi=100.0, unit="m")
        V.number(self, "alpha1", lo=0.0, lo_open=True, hi=1e3, unit="1/s")
        V.number(self, "alpha2", lo=0.0, lo_open=True, hi=1e3, unit="1/s")
        V.number(self, "neighbour_accel", lo=0.0, hi=1e3, unit="m/s^2")
        V.number(self, "alpha2_scanner", lo=0.0, lo_open=True, hi=1e3, unit="1/s")
        V.number(self, "alpha1_scanner", lo=0.0, lo_open=True, hi=1e3, unit="1/s")
        V.number(self, "alpha2_recover", lo=0.0, lo_open=True, hi=1e3, unit="1/s")
        V.number(self, "backup_horizon_s", lo=0.0, hi=10.0, unit="s")
        V.number(self, "margin_scanner_m", lo=0.0, hi=100.0, unit="m")
        V.number(self, "detour_after_s", lo=0.0, hi=1e3, unit="s")
        V.number(self, "detour_speed", lo=0.0, lo_open=True, hi=1e3, unit="m/s")
        V.number(self, "detour_max_s", lo=0.0, lo_open=True, hi=1e4, unit="s")
        V.number(self, "msg_accel", lo=0.0, hi=1e3, unit="m/s^2")
        V.number(self, "msg_accel_gain", lo=0.0, hi=1e3, unit="")
        V.number(self, "msg_margin_max_m", lo=0.0, hi=100.0, unit="m")
        V.number(self, "launch_plan_s", lo=0.0, hi=60.0, unit="s")
        if self.leader_messages not in LEADER_MESSAGES:
            raise ValueError(f"cbf leader_messages must be one of {list(LEADER_MESSAGES)}, "
                             f"got {self.leader_messages!r}")
        if self.msg_model not in MSG_MODELS:
            raise ValueError(f"cbf msg_model must be one of {list(MSG_MODELS)}, got {self.msg_model!r}")
        if self.adapt_authority not in ADAPT_AUTHORITY:
            raise ValueError(f"cbf adapt_authority must be one of {list(ADAPT_AUTHORITY)}, "
                             f"got {self.adapt_authority!r}")

    @classmethod
    def from_options(cls, value=None) -> CBFParams:
        if value is None:
            return cls()
        if isinstance(value, CBFParams):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"cbf must be a CBFParams or a dict of its fields, got {value!r}")
        allowed = ["margin_m", "alpha1", "alpha2", "neighbour_accel", "alpha2_scanner", "alpha1_scanner",
                   "alpha2_recover", "backup_horizon_s", "adapt_authority", "margin_scanner_m", "detour_after_s",
                   "detour_speed", "detour_max_s", "leader_messages", "msg_accel", "msg_accel_gain",
                   "msg_margin_max_m", "msg_model", "launch_plan_s"]
        for k in value:
            if k not in allowed:
                raise ValueError(f"unknown cbf option {k!r}; allowed: {allowed}")
        return cls(**value)


class SafetyRec(NamedTuple):
    """The filter's constants (SI units)."""

    dist: float  # D (m)
    k1: float  # alpha1 + alpha2 (1/s)
    k0: float  # alpha1 alpha2 (1/s^2)
    a_nb: float  # m/s^2
    K1: float  # Eq. 16 gains (1/s)
    K2: float
    s_u: float  # action scale (m/s per unit action)
    s_v: float
    v_u: float  # velocity limits (m/s; inf = none)
    v_v: float
    f_u: float  # force limits (N; inf = none)
    f_v: float
    k1_scan: float  # alpha1_scanner + alpha2_scanner (1/s): k1 under the scanner
    k0_scan: float  # alpha1_scanner alpha2_scanner (1/s^2)
    a1: float  # alpha1 (1/s)
    k1_rec: float  # alpha1 + alpha2_recover (1/s): k1 where psi_1 = h' + alpha1 h < 0 (ideal, acoustic)
    k0_rec: float  # alpha1 alpha2_recover (1/s^2)
    K3: float  # Eq. 16 yaw gain (1/s)
    s_r: float  # yaw action scale (rad/s per unit action)
    v_r: float  # yaw-rate limit (rad/s; inf = none)
    horizon: float  # backup_horizon_s (s); 0: no backup
    r_safe: float  # the safety radius (m): a backup candidate is safe when it keeps more than this
    dist_scan: float  # D under the scanner: safety radius + margin_scanner_m (m)
    dt_after: float  # detour_after_s (s); 0: no detours
    dt_speed: float  # detour_speed (m/s)
    dt_max: float  # detour_max_s (s)
    msg_acc: float  # msg_accel (m/s^2): the dead-reckoned leader's margin 0.5 a tau^2, a at least this ...
    msg_gain: float  # ... and at least msg_accel_gain times the acceleration the last message revealed ...
    msg_dmax: float  # ... up to msg_margin_max_m (m)
    k1_scan_l: float  # alpha1 + alpha2_scanner (1/s): k1 of the leader's row under the scanner
    k0_scan_l: float  # alpha1 alpha2_scanner (1/s^2)


def safety_rec(params: CBFParams, safety_radius: float, gains, scale, limits) -> SafetyRec:
    sp, fm = limits.speed, limits.force
    return SafetyRec(float(safety_radius) + params.margin_m, params.alpha1 + params.alpha2,
                     params.alpha1 * params.alpha2, params.neighbour_accel, gains.K1, gains.K2, float(scale[0]),
                     float(scale[1]), float(sp[0]), float(sp[1]), float(fm[0]), float(fm[1]),
                     params.alpha1_scanner + params.alpha2_scanner, params.alpha1_scanner * params.alpha2_scanner,
                     params.alpha1, params.alpha1 + params.alpha2_recover,
                     params.alpha1 * params.alpha2_recover, gains.K3, float(scale[2]), float(sp[2]),
                     params.backup_horizon_s, float(safety_radius),
                     float(safety_radius) + params.margin_scanner_m, params.detour_after_s,
                     params.detour_speed, params.detour_max_s, params.msg_accel,
                     params.msg_accel_gain, params.msg_margin_max_m, params.alpha1 + params.alpha2_scanner,
                     params.alpha1 * params.alpha2_scanner)  # fmt: skip


# ---------------------------------------------------------------------------------------------- the 2-D QP
@inlined
def _worst(x0, x1, A, b, m):
    """Largest violation max_k (A_k x - b_k) over the first m rows (<= 0: feasible)."""
    w = -math.inf
    for k in range(m):
        w = max(w, A[k, 0] * x0 + A[k, 1] * x1 - b[k])
    return w


@inlined
def _consider(c0, c1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best):
    """Keep candidate (c0, c1) in best = [x0, x1, cost, worst violation, feasible] if it is feasible (every row
    and the box) and cheaper than the best so far."""
    w = max(_worst(c0, c1, A, b, m + 4), -1.0)
    c = (c0 - n0) ** 2 + (c1 - n1) ** 2
    if w <= FEAS_TOL:
        if best[4] == 0.0 or c < best[2]:
            best[0], best[1], best[2], best[3], best[4] = c0, c1, c, w, 1.0


@inlined
def _take_minimax(c0, c1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best):
    """Keep candidate (c0, c1) in best[0:4] if it lies in the box and has a smaller worst violation (then cost)."""
    tol = 1e-12
    if c0 < lo0 - tol or c0 > hi0 + tol or c1 < lo1 - tol or c1 > hi1 + tol:
        return
    c0, c1 = min(max(c0, lo0), hi0), min(max(c1, lo1), hi1)
    w = _worst(c0, c1, A, b, m)
    c = (c0 - n0) ** 2 + (c1 - n1) ** 2
    if w < best[3] - 1e-15 or (abs(w - best[3]) <= 1e-15 and c < best[2]):
        best[0], best[1], best[2], best[3] = c0, c1, c, w


@jitable
def minimax_box(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best):
    """The box point minimising the worst violation max_k (A_k x - b_k) of the first m rows (ties: nearest to
    the nominal point), i.e. the LP min t s.t. A_k x - b_k <= t, lo <= x <= hi, by its vertices: three rows
    active, two rows and a box edge, or a box corner. Writes best[0:4] = x0, x1, cost, worst violation."""
    best[2], best[3] = math.inf, math.inf
    for c0 in (lo0, hi0):
        for c1 in (lo1, hi1):
            _take_minimax(c0, c1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    for i in range(m):
        for j in range(i + 1, m):
            # rows i, j equally violated (a_i - a_j) . x = b_i - b_j, on each box edge
            e0, e1, f = A[i, 0] - A[j, 0], A[i, 1] - A[j, 1], b[i] - b[j]
            if abs(e1) > 1e-14:
                for c0 in (lo0, hi0):
                    _take_minimax(c0, (f - e0 * c0) / e1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
            if abs(e0) > 1e-14:
                for c1 in (lo1, hi1):
                    _take_minimax((f - e1 * c1) / e0, c1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
            for k in range(j + 1, m):
                g0, g1, gf = A[i, 0] - A[k, 0], A[i, 1] - A[k, 1], b[i] - b[k]
                det = e0 * g1 - e1 * g0
                if abs(det) > 1e-14:
                    _take_minimax((f * g1 - e1 * gf) / det, (e0 * gf - f * g0) / det, n0, n1, A, b, m, lo0, hi0,
                                  lo1, hi1, best)  # fmt: skip


@jitable
def _enumerate(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best):
    """The feasible candidate of least cost (qp2's enumeration); best[4] = 1 if there is one."""
    L = m + 4
    best[0], best[1], best[2], best[3], best[4] = n0, n1, math.inf, math.inf, 0.0
    _consider(n0, n1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    if best[4] == 1.0:
        return
    for k in range(L):
        a0, a1 = A[k, 0], A[k, 1]
        nn = a0 * a0 + a1 * a1
        if nn <= 0.0:
            continue
        t = (a0 * n0 + a1 * n1 - b[k]) / nn
        _consider(n0 - t * a0, n1 - t * a1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    for k in range(L):
        for q in range(k + 1, L):
            det = A[k, 0] * A[q, 1] - A[k, 1] * A[q, 0]
            if abs(det) <= 1e-12:  # rows are unit vectors: parallel lines
                continue
            c0 = (b[k] * A[q, 1] - A[k, 1] * b[q]) / det
            c1 = (A[k, 0] * b[q] - b[k] * A[q, 0]) / det
            _consider(c0, c1, n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)


@jitable
def qp2(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best):
    """min (x0 - n0)^2 + (x1 - n1)^2 s.t. A[:m] x <= b[:m] and lo <= x <= hi: exact by enumeration.

    A, b need room for m + 4 rows (the box is written into rows m..m+3); best: a scratch array of 5. In 2-D at
    most two constraints are active at the minimiser (KKT), so it is one of: the nominal point, its projection
    on one constraint line (barrier row or box edge), or the intersection of two lines; the feasible candidate
    of least cost is the solution. Returns (x0, x1, feasible); if no candidate is feasible (the rows and the
    box have no common point), the point of the box nearest the nominal one among those of least worst
    violation (:func:`minimax_box`, then this QP with every row relaxed by that violation; rows are
    normalised, so violations are distances in action units).
    """
    A[m, 0], A[m, 1], b[m] = 1.0, 0.0, hi0
    A[m + 1, 0], A[m + 1, 1], b[m + 1] = -1.0, 0.0, -lo0
    A[m + 2, 0], A[m + 2, 1], b[m + 2] = 0.0, 1.0, hi1
    A[m + 3, 0], A[m + 3, 1], b[m + 3] = 0.0, -1.0, -lo1
    _enumerate(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    if best[4] == 1.0:
        return best[0], best[1], True
    minimax_box(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    x0, x1, w = best[0], best[1], best[3] + 1e-12
    for k in range(m):
        b[k] += w
    _enumerate(n0, n1, A, b, m, lo0, hi0, lo1, hi1, best)
    for k in range(m):
        b[k] -= w
    if best[4] == 1.0:
        return best[0], best[1], False
    return x0, x1, False


@kernel
def solve_qp2(x_nom, A, b, lo, hi):
    """:func:`qp2` for one problem from Python (tests, benchmarks): rows A (m, 2) x <= b (normalised here), box
    lo <= x <= hi. Returns (x (2,), feasible)."""
    m = A.shape[0]
    AA = np.empty((m + 4, 2))
    bb = np.empty(m + 4)
    for k in range(m):
        nn = np.sqrt(A[k, 0] ** 2 + A[k, 1] ** 2)
        AA[k, 0], AA[k, 1], bb[k] = A[k, 0] / nn, A[k, 1] / nn, b[k] / nn
    best = np.empty(5)
    x0, x1, ok = qp2(x_nom[0], x_nom[1], AA, bb, m, lo[0], hi[0], lo[1], hi[1], best)
    out = np.empty(2)
    out[0], out[1] = x0, x1
    return out, ok


# ---------------------------------------------------------------------------------------------- the filter
@inlined
def _axis_box(vel, g, s, vmax, fmax, mass, K):
    """One axis of the command box (normalised units): the action box [-1, 1], the velocity limit, and the force
    limit through nu' = K (V_c - nu): m (K (V_c - nu) - g) within +-fmax (dropped if it excludes the rest)."""
    lo, hi = max(-1.0, -vmax / s), min(1.0, vmax / s)
    if math.isfinite(fmax):
        fl = (vel + (g - fmax / mass) / K) / s
        fh = (vel + (g + fmax / mass) / K) / s
        if max(lo, fl) <= min(hi, fh):
            lo, hi = max(lo, fl), min(hi, fh)
    return lo, hi


BACKUP_DT = 0.02  # s: the backup's prediction step
BACKUP_MAX_S = 3.0  # s: the longest horizon (authority estimated low)
BACKUP_STEPS = int(BACKUP_MAX_S / BACKUP_DT + 0.5)  # the most prediction steps


@jitable
def _predicted_clearance(uc, vc, rc, u, v, r, nbr, m, rec, th, fut, q):
    """Least predicted distance to the m perceived vehicles nbr[k] = (d_x, d_y, w_u, w_v, a_x, a_y) (the follower's
    frame now) over ``rec.horizon`` when the follower holds (u_c, v_c, r_c): the follower under the nominal
    velocity loop nu' = K (V_c - nu) (Eq. 17) and Eq. 1, every other vehicle at its perceived velocity and
    acceleration (Euler steps of BACKUP_DT); row q (-1: none) is instead at fut[i - 1] (its planned positions
    in the follower's frame now, module docstring "Launch plan") for the first len(fut) steps i."""
    px = py = 0.0
    c, s = 1.0, 0.0  # the heading's cos/sin, rotated step by step (no transcendental call per step)
    uu, vv, rr = u, v, r
    best = math.inf
    # a slower vehicle needs longer to brake: the horizon grows as 1/theta (at most BACKUP_MAX_S)
    n_steps = int(min(rec.horizon / th, max(rec.horizon, BACKUP_MAX_S)) / BACKUP_DT + 0.5)
    for i in range(1, n_steps + 1):
        px += BACKUP_DT * (c * uu - s * vv)
        py += BACKUP_DT * (s * uu + c * vv)
        dph = BACKUP_DT * rr  # cos to 2nd, sin to 3rd order: below 4e-8 a step while |r| <= 1.5 rad/s
        cd, sd = 1.0 - 0.5 * dph * dph, dph - dph * dph * dph / 6.0
        c, s = c * cd - s * sd, s * cd + c * sd
        uu += BACKUP_DT * th * rec.K1 * (uc - uu)
        vv += BACKUP_DT * th * rec.K2 * (vc - vv)
        rr += BACKUP_DT * th * rec.K3 * (rc - rr)
        tt = i * BACKUP_DT
        for k in range(m):
            # the other's displacement relative to the follower's starting frame, minus the follower's own
            if k == q and i <= fut.shape[0]:
                ex, ey = fut[i - 1, 0] - px, fut[i - 1, 1] - py
            else:
                ex = nbr[k, 0] + (nbr[k, 2] + u) * tt + 0.5 * nbr[k, 4] * tt * tt - px
                ey = nbr[k, 1] + (nbr[k, 3] + v) * tt + 0.5 * nbr[k, 5] * tt * tt - py
            best = min(best, math.sqrt(ex * ex + ey * ey))
    return best


@jitable
def backup_command(x0, x1, rc_nom, u, v, r, nbr, m, lo0, hi0, lo1, hi1, rec, th=1.0):
    """The backup (module docstring, "Backup") without a planned row: :func:`_backup`."""
    return _backup(x0, x1, rc_nom, u, v, r, nbr, m, lo0, hi0, lo1, hi1, rec, th, np.empty((0, 2)), -1, rec.r_safe)


@jitable
def _backup(x0, x1, rc_nom, u, v, r, nbr, m, lo0, hi0, lo1, hi1, rec, th, fut, q, keep):
    """The backup (module docstring, "Backup"), predicting with authority ``th``: the QP's point (x0, x1) with the
    nominal yaw rate if its predicted clearance exceeds the safety radius, else the command of the largest
    predicted clearance among the box's corners, edge midpoints and centre (surge, sway) times yaw rate -max, 0,
    +max (27; ties: the QP's point, then the first in that order); row q predicted by fut
    (:func:`_predicted_clearance`). Returns (x0, x1, r_c, clearance) in normalised surge/sway units and rad/s."""
    best = _predicted_clearance(x0 * rec.s_u, x1 * rec.s_v, rc_nom, u, v, r, nbr, m, rec, th, fut, q)
    if best > keep:
        return x0, x1, rc_nom, best
    bx0, bx1, brc = x0, x1, rc_nom
    rmax = min(rec.s_r, rec.v_r)
    for iu in range(3):
        cu = lo0 if iu == 0 else (hi0 if iu == 2 else min(max(0.0, lo0), hi0))
        for iv in range(3):
            cv = lo1 if iv == 0 else (hi1 if iv == 2 else min(max(0.0, lo1), hi1))
            for ir in range(3):
                cr = (ir - 1) * rmax
                d = _predicted_clearance(cu * rec.s_u, cv * rec.s_v, cr, u, v, r, nbr, m, rec, th, fut, q)
                if d > best:
                    best, bx0, bx1, brc = d, cu, cv, cr
    return bx0, bx1, brc, best


@inlined
def _authority(u0, v0, r0, u, v, fu, fv, dt, theta, plant):
    """The acceleration authority estimate after one period (module docstring, "Backup"): the measured mean
    surge/sway acceleration (u - u0, v - v0) / dt against the nominal plant's (Eq. 2) under the thrust (fu, fv)
    applied at the period's start, projected on the latter, clipped to [AUTH_MIN, 1] and low-passed; updated only
    when that predicted acceleration is at least AUTH_EXCITE."""
    gu, gv, _ = body_accel(u0, v0, r0, fu, fv, 0.0, plant.m11, plant.m22, plant.m33, plant.X_u, plant.Y_v,
                           plant.N_r, plant.X_uu, plant.Y_vv, plant.N_rr)  # fmt: skip
    pp = gu * gu + gv * gv
    if pp < AUTH_EXCITE * AUTH_EXCITE:
        return theta
    obs = ((u - u0) / dt * gu + (v - v0) / dt * gv) / pp
    return theta + AUTH_GAIN * (min(max(obs, AUTH_MIN), 1.0) - theta)


@inlined
def _command_box(u, v, r, rec, plant):
    """The box of (u_c, v_c) in normalised units (module docstring, "Box constraints")."""
    gu, gv, _ = body_accel(u, v, r, 0.0, 0.0, 0.0, plant.m11, plant.m22, plant.m33, plant.X_u, plant.Y_v, plant.N_r,
                           plant.X_uu, plant.Y_vv, plant.N_rr)  # fmt: skip
    lo0, hi0 = _axis_box(u, gu, rec.s_u, rec.v_u, rec.f_u, plant.m11, rec.K1)
    lo1, hi1 = _axis_box(v, gv, rec.s_v, rec.v_v, rec.f_v, plant.m22, rec.K2)
    return lo0, hi0, lo1, hi1


@inlined
def _track_authority(s_own, s_own_t, s_theta, b, j, u, v, r, aux, tb, dt, plant):
    """Update follower j's authority estimate (:func:`_authority`) from its velocity a period ago and the thrust
    the world applied then (``aux`` columns 3-4), and remember its velocity now."""
    if abs(s_own_t[b, j] - (tb - dt)) <= 1e-9:
        s_theta[b, j] = _authority(s_own[b, j, 0], s_own[b, j, 1], s_own[b, j, 2], u, v, aux[b, j + 1, 3],
                                   aux[b, j + 1, 4], dt, s_theta[b, j], plant)  # fmt: skip
    s_own[b, j, 0], s_own[b, j, 1], s_own[b, j, 2] = u, v, r
    s_own_t[b, j] = tb


@inlined
def _leader_accel(s_vel, s_t, b, j, vid, vx, vy, cr, sr, tb, dt):
    """The leader's acceleration in follower j's frame, from its earth-frame velocity (vx, vy) now (in that frame)
    and a period ago (rotated by the follower's turn since, (cos, sin) = (cr, sr)), clipped to ACCEL_CLIP; 0 when
    there is no velocity of a period ago. Remembers (vx, vy). Not the other followers': they filter too, and
    estimating each other's filtered motion closes a one-step loop between neighbours that oscillates (measured on
    F2-2: corrections of 2-4 m/s)."""
    ax = ay = 0.0
    if abs(s_t[b, j, vid] - (tb - dt)) <= 1e-9:
        px, py = s_vel[b, j, vid, 0], s_vel[b, j, vid, 1]  # in the frame of then
        ax = (vx - (cr * px + sr * py)) / dt
        ay = (vy - (-sr * px + cr * py)) / dt
        an = math.sqrt(ax * ax + ay * ay)
        if an > ACCEL_CLIP:
            ax, ay = ax * ACCEL_CLIP / an, ay * ACCEL_CLIP / an
    s_vel[b, j, vid, 0], s_vel[b, j, vid, 1] = vx, vy
    s_t[b, j, vid] = tb
    return ax, ay


@inlined
def _barrier_row(dx, dy, wu, wv, ax, ay, u, v, r, dist, rec, k1, k0, k1r, k0r, dist_d=0.0, dist_dd=0.0):
    """One row a . (u_c, v_c) <= rhs of the relative-degree-2 condition (module docstring) for a vehicle at d =
    (dx, dy) with relative velocity w = (wu, wv) and acceleration (ax, ay), all in the follower's frame; returns
    (a_0, a_1, rhs, psi_1). The class-K rate of psi_1 = h' + alpha1 h is alpha2 (k1, k0) while psi_1 >= 0 and
    alpha2_recover (k1r, k0r) once it is violated (an extended class-K function need not be odd). A distance D
    that grows at dist_d = D' (m/s), dist_dd = D'' (the dead-reckoned leader's, module docstring "Leader by
    message") adds -2 D D' to h' and -2 (D'^2 + D D'') to h''; with both 0 the row is the constant-D one, bit
    for bit."""
    dn = math.sqrt(dx * dx + dy * dy)
    h = dx * dx + dy * dy - dist * dist
    hd = 2.0 * (dx * wu + dy * wv) - 2.0 * dist * dist_d
    rhs = (2.0 * (wu * wu + wv * wv) + 2.0 * (dx * ax + dy * ay)
           + 2.0 * (rec.K1 * dx * u + rec.K2 * dy * v) + 2.0 * r * (dx * v - dy * u)
           - 2.0 * dn * rec.a_nb) - 2.0 * (dist_d * dist_d + dist * dist_dd)  # fmt: skip
    psi1 = hd + rec.a1 * h
    if psi1 >= 0.0:
        rhs = rhs + k1 * hd + k0 * h  # the sum in the order of the one-rate build
    else:
        rhs = rhs + k1r * hd + k0r * h
    return 2.0 * rec.K1 * dx * rec.s_u, 2.0 * rec.K2 * dy * rec.s_v, rhs, psi1


@inlined
def _detour(n0, n1, A, b, m, nbr, rid, u, v, b_, j, tb, dt, rec, s_det, s_det_t, s_stall, s_side):
    """The nominal command of a stalled follower (module docstring, "Deadlock"): unchanged unless the follower
    is on a detour round vehicle s_det[b_, j], in which case its velocity relative to that vehicle keeps its
    magnitude and turns to the tangent of the barrier on the detour's side. Updates the detour state."""
    q = -1
    if s_det[b_, j] >= 0:
        for i in range(m):
            if rid[i] == s_det[b_, j]:
                q = i
        if q < 0 or A[q, 0] * n0 + A[q, 1] * n1 <= b[q] or tb - s_det_t[b_, j] > rec.dt_max:
            if q >= 0 and tb - s_det_t[b_, j] > rec.dt_max:
                s_side[b_, j] = -s_side[b_, j]  # the next detour goes round the other side
            s_det[b_, j] = -1
            s_stall[b_, j] = 0.0
            q = -1
    if q < 0:  # the stall test, on the vehicle of the most-violated row
        k, pen = 0, -math.inf
        for i in range(m):
            p = A[i, 0] * n0 + A[i, 1] * n1 - b[i]
            if p > pen:
                k, pen = i, p
        w = math.sqrt(nbr[k, 2] * nbr[k, 2] + nbr[k, 3] * nbr[k, 3])
        s_stall[b_, j] = s_stall[b_, j] + dt if w < rec.dt_speed else 0.0
        if s_stall[b_, j] < rec.dt_after:
            return n0, n1
        s_det[b_, j], s_det_t[b_, j], q = rid[k], tb, k
    # the vehicle's velocity in action units (follower frame) and the nominal relative to it
    c0, c1 = (u + nbr[q, 2]) / rec.s_u, (v + nbr[q, 3]) / rec.s_v
    r0, r1 = n0 - c0, n1 - c1
    mag = math.sqrt(r0 * r0 + r1 * r1)
    sd = s_side[b_, j]
    return c0 + mag * sd * A[q, 1], c1 - mag * sd * A[q, 0]


@inlined
def _reckon(msg, tau):
    """The earth-frame position (x, y) and heading change dth of the leader dead-reckoned for tau from its message
    msg = (x, y, phi, u, v, r) under the message's constant twist (:func:`~auvform_env.dynamics.twist_arc`)."""
    ddx, ddy, dth = twist_arc(msg[3], msg[4], msg[5], tau)
    c, s = math.cos(msg[2]), math.sin(msg[2])
    return msg[0] + c * ddx - s * ddy, msg[1] + s * ddx + c * ddy, dth


@inlined
def _message_leader(msg, tau, x, y_, phi, u, v):
    """The leader dead-reckoned from the last message (module docstring, "Leader by message"): its position,
    velocity and acceleration relative to the follower at (x, y_, phi) moving at (u, v), in the follower's frame.
    msg = (x, y, phi, u, v, r) of the leader when sent (earth frame), tau its age (s)."""
    xl, yl, dth = _reckon(msg, tau)
    ex, ey = xl - x, yl - y_
    c, s = math.cos(msg[2] + dth), math.sin(msg[2] + dth)
    vx, vy = c * msg[3] - s * msg[4], s * msg[3] + c * msg[4]  # the leader's earth velocity now
    c, s = math.cos(phi), math.sin(phi)
    wx, wy = vx - (c * u - s * v), vy - (s * u + c * v)
    ax, ay = -msg[5] * vy, msg[5] * vx  # its constant twist's (centripetal) acceleration
    return (c * ex + s * ey, -s * ex + c * ey, c * wx + s * wy, -s * wx + c * wy, c * ax + s * ay,
            -s * ax + c * ay)  # fmt: skip


@inlined
def _reveal(m, ts, s_msg, s_msg_t, s_msg_a, b, j):
    """A new message m sent at ts (module docstring, "Leader by message"): the acceleration a = 2 e / T^2 that
    explains the miss e of the previous message's dead reckoning over the T between their send times; remember
    m."""
    T = ts - s_msg_t[b, j]
    if math.isfinite(T) and T > 0.0:
        xl, yl, _ = _reckon(s_msg[b, j], T)
        ex, ey = m[0] - xl, m[1] - yl
        s_msg_a[b, j] = 2.0 * math.sqrt(ex * ex + ey * ey) / (T * T)
    _remember(m, ts, s_msg, s_msg_t, b, j)


@inlined
def _remember(m, ts, s_msg, s_msg_t, b, j):
    """Follower j of env b has used message m, sent at ts."""
    for i in range(6):
        s_msg[b, j, i] = m[i]
    s_msg_t[b, j] = ts


@inlined
def _shadow_slot(sh_sent, b, ts):
    """The shadow of env b flown from the message sent at ts (:class:`~auvform_env.launch.LeaderShadows`), or
    -1 when it is no longer kept (its shadow went to a newer message)."""
    for i in range(sh_sent.shape[1]):
        if sh_sent[b, i] == ts:
            return i
    return -1


@inlined
def _reveal_shadow(sh_y, sh_sent, ts, s_msg_t, s_msg_a, b, j):
    """A new message sent at ts, predicted by the autopilot (module docstring, "Leader by message"): the
    acceleration a = 2 e / T^2 that explains the distance e between its shadow and the last message's, both flown
    to the present, over the T between their send times. Returns False (nothing set) when either shadow is gone;
    the caller then compares the dead reckoning (:func:`_reveal`)."""
    T = ts - s_msg_t[b, j]
    i, k = _shadow_slot(sh_sent, b, ts), _shadow_slot(sh_sent, b, s_msg_t[b, j])
    if not (math.isfinite(T) and T > 0.0 and i >= 0 and k >= 0):
        return False
    ex, ey = sh_y[b, i, 0] - sh_y[b, k, 0], sh_y[b, i, 1] - sh_y[b, k, 1]
    s_msg_a[b, j] = 2.0 * math.sqrt(ex * ex + ey * ey) / (T * T)
    return True


@inlined
def _message_row(m, tau_r, tau, revealed, x, y_, phi, u, v, r, dist, rec, k1, k0, k1r, k0r):
    """The row of the leader predicted from its last message of age tau (module docstring, "Leader by
    message"): m = (x, y, phi, u, v, r) dead-reckoned for tau_r under its constant twist (tau_r = tau: the
    message itself; 0: its autopilot shadow, already flown to the present). Its distance is D + min(0.5 a tau^2,
    msg_margin_max_m), a = max(msg_accel, msg_accel_gain x the ``revealed`` acceleration), with that distance's
    derivatives. Returns the leader (d, w, a in the follower's frame) and :func:`_barrier_row`'s (a_0, a_1, rhs,
    psi_1)."""
    dx, dy, wu, wv, ax, ay = _message_leader(m, tau_r, x, y_, phi, u, v)
    acc = max(rec.msg_acc, rec.msg_gain * revealed)
    dm, dmd, dmdd = 0.5 * acc * tau * tau, acc * tau, acc
    if dm >= rec.msg_dmax:
        dm, dmd, dmdd = rec.msg_dmax, 0.0, 0.0
    a0, a1, rhs, psi1 = _barrier_row(dx, dy, wu, wv, ax, ay, u, v, r, dist + dm, rec, k1, k0, k1r, k0r, dmd, dmdd)
    return dx, dy, wu, wv, ax, ay, a0, a1, rhs, psi1


@inlined
def _plan_row(p, x, y_, phi, u, v, r, dist, rec, k1, k0, k1r, k0r):
    """The row of the leader of the launch plan p = (x, y, vx, vy, ax, ay) (earth frame; module docstring,
    "Launch plan") for the follower at (x, y_, phi) moving at (u, v): returns the leader (d, w, a in the
    follower's frame, a clipped to ACCEL_CLIP as an estimated one) and :func:`_barrier_row`'s (a_0, a_1, rhs,
    psi_1)."""
    c, s = math.cos(phi), math.sin(phi)
    ex, ey = p[0] - x, p[1] - y_
    wx, wy = p[2] - (c * u - s * v), p[3] - (s * u + c * v)
    ax, ay = p[4], p[5]
    an = math.sqrt(ax * ax + ay * ay)
    if an > ACCEL_CLIP:
        ax, ay = ax * ACCEL_CLIP / an, ay * ACCEL_CLIP / an
    dx, dy, wu, wv = c * ex + s * ey, -s * ex + c * ey, c * wx + s * wy, -s * wx + c * wy
    fx, fy = c * ax + s * ay, -s * ax + c * ay
    a0, a1, rhs, psi1 = _barrier_row(dx, dy, wu, wv, fx, fy, u, v, r, dist, rec, k1, k0, k1r, k0r)
    return dx, dy, wu, wv, fx, fy, a0, a1, rhs, psi1


@inlined
def _plan_ahead(plan, b, k, x, y_, phi, dt, fut):
    """fut[i - 1] = the planned leader plan[b] at BACKUP_DT i after period k (the nearest period), in the frame of
    the follower at (x, y_, phi); as far as the plan reaches. Returns how many."""
    c, s = math.cos(phi), math.sin(phi)
    nf = 0
    for i in range(1, fut.shape[0] + 1):
        kk = k + int(i * BACKUP_DT / dt + 0.5)
        if kk >= plan.shape[1]:
            break
        ex, ey = plan[b, kk, 0] - x, plan[b, kk, 1] - y_
        fut[i - 1, 0], fut[i - 1, 1] = c * ex + s * ey, -s * ex + c * ey
        nf = i
    return nf


@inlined
def _add_row(A, bb, nbr, rid, m, a0, a1, rhs, psi1, dx, dy, wu, wv, ax, ay, vid, n0, n1):
    """Store row m of the QP (unit-normalised: violations in action units) and its vehicle; skip a row with no
    command direction (on top of each other). Returns (rows now, this row closes faster than psi_1 >= 0 allows,
    the nominal (n0, n1) violates it)."""
    na = math.sqrt(a0 * a0 + a1 * a1)
    if na <= 0.0:
        return m, False, False
    A[m, 0], A[m, 1], bb[m] = a0 / na, a1 / na, rhs / na
    nbr[m, 0], nbr[m, 1], nbr[m, 2], nbr[m, 3], nbr[m, 4], nbr[m, 5] = dx, dy, wu, wv, ax, ay
    rid[m] = vid
    return m + 1, psi1 < 0.0, A[m, 0] * n0 + A[m, 1] * n1 > bb[m]


@jitable
def _new_message(msg, msg_sent, sh_y, sh_sent, use_sh, s_msg, s_msg_t, s_msg_a, b, j):
    """Follower j of env b holds a message it has not used (module docstring, "Leader by message"): how far the
    last one's prediction missed, by their shadows where both are kept (:func:`_reveal_shadow`), else by the
    dead reckoning (:func:`_reveal`); the message is remembered either way."""
    if not (use_sh and _reveal_shadow(sh_y, sh_sent, msg_sent[b, j], s_msg_t, s_msg_a, b, j)):
        _reveal(msg[b, j], msg_sent[b, j], s_msg, s_msg_t, s_msg_a, b, j)
    else:
        _remember(msg[b, j], msg_sent[b, j], s_msg, s_msg_t, b, j)


@jitable
def _leader_row(A, bb, nbr, rid, m, planned, plan, k, use_msg, have_msg, msg, msg_sent, msg_age, s_msg_a, use_sh,
                sh_y, sh_sent, b, j, x, y_, phi, u, v, r, dist, rec, k1, k0, k1r, k0r, n0, n1):  # fmt: skip
    """The leader's row that the neighbour block does not give, for follower j of env b at (x, y_, phi) moving at
    (u, v, r): while ``planned``, its launch plan at period k (ideal sensing's distance and rates; module
    docstring, "Launch plan"); else, under acoustic sensing, its last message, flown on by its shadow where kept
    (:func:`_message_row`). Added to the QP by :func:`_add_row`; returns (rows now, the row closes faster than
    psi_1 >= 0 allows, the nominal command violates it, the plan's row index or -1, the plan's row closes)."""
    if planned:
        dx, dy, wu, wv, ax, ay, a0, a1, rhs, psi1 = _plan_row(plan[b, k], x, y_, phi, u, v, r, rec.dist, rec, rec.k1,
                                                              rec.k0, rec.k1_rec, rec.k0_rec)  # fmt: skip
        q = m
        m, cl, vi = _add_row(A, bb, nbr, rid, m, a0, a1, rhs, psi1, dx, dy, wu, wv, ax, ay, 0, n0, n1)
        return m, cl, vi, q, cl
    if use_msg and have_msg[b, j]:
        i = _shadow_slot(sh_sent, b, msg_sent[b, j]) if use_sh else -1
        m_b, tau_r = (sh_y[b, i], 0.0) if i >= 0 else (msg[b, j], msg_age[b, j])
        dx, dy, wu, wv, ax, ay, a0, a1, rhs, psi1 = _message_row(m_b, tau_r, msg_age[b, j], s_msg_a[b, j], x, y_, phi,
                                                                 u, v, r, dist, rec, k1, k0, k1r, k0r)  # fmt: skip
        m, cl, vi = _add_row(A, bb, nbr, rid, m, a0, a1, rhs, psi1, dx, dy, wu, wv, ax, ay, 0, n0, n1)
        return m, cl, vi, -1, False
    return m, False, False, -1, False


@jitable
def _correct(u_in, b, j, x, y_, phi, u, v, r, n0, n1, violated, closing, q_plan, th, A, bb, m, nbr, rid, best, fut,
             plan, k, tb, dt, rec, plant, s_det, s_det_t, s_stall, s_side, active, infeasible, corr):  # fmt: skip
    """The filtered command of follower j of env b, written into u_in (module docstring): the QP's point where a
    row is violated (after a detour's turn when the follower is stalled, "Deadlock"), the nominal (n0, n1)
    otherwise; then the backup ("Backup") where a row closes faster than psi_1 >= 0 allows, the QP is infeasible
    or the authority th is low, with the planned leader (row q_plan) predicted over the horizon from its plan
    at period k. Sets infeasible, active and corr (the surge/sway correction, m/s)."""
    lo0, hi0, lo1, hi1 = _command_box(u, v, r, rec, plant)
    if violated:
        if rec.dt_after > 0.0:
            n0, n1 = _detour(n0, n1, A, bb, m, nbr, rid, u, v, b, j, tb, dt, rec, s_det, s_det_t, s_stall, s_side)
        x0, x1, ok = qp2(n0, n1, A, bb, m, lo0, hi0, lo1, hi1, best)
    else:  # the planned leader closes in: its predicted clearance is checked (docstring, "Launch plan")
        x0, x1, ok = n0, n1, True
    infeasible[b, j] = not ok
    # a follower of low authority brakes late whatever psi_1 says: then every acting period is checked
    if rec.horizon > 0.0 and (closing or not ok or th < 1.0):
        nf = 0
        if q_plan >= 0 and q_plan < m and rid[q_plan] == 0:  # the planned leader over the horizon
            nf = _plan_ahead(plan, b, k, x, y_, phi, dt, fut)
        rc_nom = u_in[b, j, 2]
        x0, x1, rc, _ = _backup(x0, x1, rc_nom, u, v, r, nbr, m, lo0, hi0, lo1, hi1, rec, th, fut[:nf],
                                q_plan if nf > 0 else -1, rec.dist if nf > 0 else rec.r_safe)  # fmt: skip
        u_in[b, j, 2] = rc
        active[b, j] = violated or rc != rc_nom or x0 != n0 or x1 != n1
    du, dv = x0 * rec.s_u - u_in[b, j, 0], x1 * rec.s_v - u_in[b, j, 1]
    u_in[b, j, 0] = x0 * rec.s_u
    u_in[b, j, 1] = x1 * rec.s_v
    corr[b, j] = math.sqrt(du * du + dv * dv)


@jitable
def _neighbour_rows(A, bb, nbr, rid, ob, ids, K, planned, estimate, s_vel, s_t, b, j, u, v, r, cr, sr, tb, dt, dist,
                    rec, lead, others, n0, n1):  # fmt: skip
    """The rows of the vehicles in follower j's neighbour block ob (ids: their vehicle ids), the leader's at the
    rates ``lead``, the others' at ``others`` ((k1, k0, k1r, k0r) each); the leader is left out while ``planned``
    (the plan's row stands for it). Returns (rows, some vehicle closes faster than the velocity-level condition
    allows, the nominal command violates some row)."""
    m, closing, violated = 0, False, False
    for k in range(K):
        q = NB0 + NBW * k
        if ob[q + 5] == 0.0:
            continue
        dx, dy, wu, wv = ob[q], ob[q + 1], ob[q + 2], ob[q + 3]
        # the leader's acceleration (follower frame), from its velocity a period ago; not the other
        # followers': they filter too, and estimating each other's filtered motion closes a one-step
        # loop between neighbours that oscillates (measured on F2-2: corrections of 2-4 m/s)
        ax = ay = 0.0
        vid = ids[k]
        if planned and vid == 0:
            continue  # the plan's row below stands for the scanned leader
        if estimate and vid == 0:
            ax, ay = _leader_accel(s_vel, s_t, b, j, vid, wu + u, wv + v, cr, sr, tb, dt)
        k1, k0, k1r, k0r = lead if vid == 0 else others
        a0, a1, rhs, psi1 = _barrier_row(dx, dy, wu, wv, ax, ay, u, v, r, dist, rec, k1, k0, k1r, k0r)
        m, cl, vi = _add_row(A, bb, nbr, rid, m, a0, a1, rhs, psi1, dx, dy, wu, wv, ax, ay, vid, n0, n1)
        closing, violated = closing or cl, violated or vi
    return m, closing, violated


def _filter(u_in, y, t, nb_obs, nb_id, st, estimate, adapt, aux, dt, rec, plant, active, corr, infeasible, msg,
            msg_sent, msg_age, have_msg, use_msg, sh_y, sh_sent, use_sh, plan, steps, plan_use, use_plan,
            n_chunks):  # fmt: skip
    """Filter the held velocity commands u_in (B, N, 3) in place (module docstring); nb_obs: (B, N, D) layout-2
    buffers whose neighbour block the followers perceive, nb_id (B, N, K) the vehicle in each slot; st: the
    :class:`FilterState`; active/corr/infeasible: (B, N) outputs. ``use_msg``: add the leader dead-reckoned from
    the last message msg (B, N, 6), sent at msg_sent, aged msg_age, where have_msg, and with ``use_sh`` predict it
    by its shadow (sh_y (B, R, 6) flown from the messages sent at sh_sent (B, R)) where kept; ``use_plan``: the
    leader's row
    is plan[b, steps[b]] (B, P, 6) while steps[b] < plan_use <= P (module docstring, "Launch plan")."""
    B, n = u_in.shape[0], u_in.shape[1]
    K = (nb_obs.shape[2] - NB0) // NBW
    # unpacked before the prange: numba's parfor pass drops writes to arrays reached through a NamedTuple
    # inside a prange body (numba #5872, #7135, #10338; found in perceive.py)
    s_vel, s_t, s_phi, s_own, s_own_t, s_theta = st.vel, st.t, st.phi, st.own, st.own_t, st.theta
    s_det, s_det_t, s_stall, s_side = st.det, st.det_t, st.stall, st.side
    s_msg, s_msg_t, s_msg_a = st.msg, st.msg_t, st.msg_a
    k1, k0 = (rec.k1, rec.k0) if estimate else (rec.k1_scan, rec.k0_scan)  # the scanner's rates (docstring)
    k1r, k0r = (rec.k1_rec, rec.k0_rec) if estimate else (rec.k1_scan, rec.k0_scan)
    # under the scanner the leader's row keeps alpha1: it does not yield (CBFParams.alpha1_scanner)
    k1l, k0l = (k1, k0) if estimate else (rec.k1_scan_l, rec.k0_scan_l)
    k1rl, k0rl = (k1r, k0r) if estimate else (rec.k1_scan_l, rec.k0_scan_l)
    dist = rec.dist if estimate else rec.dist_scan  # the scanner's margin (docstring)
    for c in prange(n_chunks):
        A = np.empty((K + 4, 2))
        bb = np.empty(K + 4)
        best = np.empty(5)
        nbr = np.empty((K + 1, 6))  # the rows' vehicles, for the backup
        rid = np.empty(K + 1, np.int64)  # and their ids, for a detour
        fut = np.empty((BACKUP_STEPS, 2))  # the planned leader over the backup's horizon
        for b in range(c * B // n_chunks, (c + 1) * B // n_chunks):
            tb = t[b]
            for j in range(n):
                o = 6 + 6 * j
                phi, u, v, r = y[b, o + 2], y[b, o + 3], y[b, o + 4], y[b, o + 5]
                n0, n1 = u_in[b, j, 0] / rec.s_u, u_in[b, j, 1] / rec.s_v
                if adapt:  # the follower's own acceleration authority, for the backup's prediction
                    _track_authority(s_own, s_own_t, s_theta, b, j, u, v, r, aux, tb, dt, plant)
                dphi = phi - s_phi[b, j]
                cr, sr = math.cos(dphi), math.sin(dphi)
                if use_msg and have_msg[b, j] and msg_sent[b, j] != s_msg_t[b, j]:  # also under the plan, for after it
                    _new_message(msg, msg_sent, sh_y, sh_sent, use_sh, s_msg, s_msg_t, s_msg_a, b, j)
                # a follower whose authority is estimated low brakes slower than the rate between followers
                # presumes: all its rows keep alpha1 (CBFParams.alpha1_scanner)
                low = adapt and s_theta[b, j] < AUTH_DETECT
                planned = False
                if use_plan:  # under acoustic sensing, until a message from after the start (docstring)
                    planned = steps[b] < plan_use or (use_msg and not s_msg_t[b, j] > 0.0 and steps[b] < 2 * plan_use)
                # the leader's row keeps alpha1, and every row of a low-authority follower (docstring)
                kf = (k1l, k0l, k1rl, k0rl) if low else (k1, k0, k1r, k0r)
                m, closing, violated = _neighbour_rows(A, bb, nbr, rid, nb_obs[b, j], nb_id[b, j], K, planned,
                                                       estimate, s_vel, s_t, b, j, u, v, r, cr, sr, tb, dt, dist,
                                                       rec, (k1l, k0l, k1rl, k0rl), kf, n0, n1)  # fmt: skip
                m, cl, vi, q_plan, plan_closing = _leader_row(
                    A, bb, nbr, rid, m, planned, plan, steps[b], use_msg, have_msg, msg, msg_sent, msg_age, s_msg_a,
                    use_sh, sh_y, sh_sent, b, j, y[b, o], y[b, o + 1], phi, u, v, r, dist, rec, k1, k0, k1r, k0r, n0,
                    n1)  # fmt: skip
                closing, violated = closing or cl, violated or vi
                s_phi[b, j] = phi
                active[b, j] = violated
                infeasible[b, j] = False
                corr[b, j] = 0.0
                if not violated:
                    s_det[b, j], s_stall[b, j] = -1, 0.0
                    if not (plan_closing and rec.horizon > 0.0):
                        continue  # a no-op, bit for bit
                th = s_theta[b, j] if adapt and s_theta[b, j] < AUTH_DETECT else 1.0
                _correct(u_in, b, j, y[b, o], y[b, o + 1], phi, u, v, r, n0, n1, violated, closing, q_plan, th, A, bb,
                         m, nbr, rid, best, fut, plan, steps[b], tb, dt, rec, plant, s_det, s_det_t, s_stall, s_side,
                         active, infeasible, corr)  # fmt: skip


_filter_serial = kernel(_filter)
_filter_parallel = parallel_kernel(renamed(_filter, "_filter_parallel"))


class FilterState(NamedTuple):
    """What the filter remembers between periods: each perceived vehicle's velocity (follower frame) and when,
    each follower's own velocity and authority estimate, and its deadlock detour (module docstring)."""

    vel: np.ndarray  # (B, N, N + 1, 2) by vehicle id (0 the leader, 1 + m follower m)
    t: np.ndarray  # (B, N, N + 1) time of that velocity (s); -inf: none
    phi: np.ndarray  # (B, N) the follower's heading then (rad)
    own: np.ndarray  # (B, N, 3) the follower's own body velocity (u, v, r) a period ago
    own_t: np.ndarray  # (B, N) its time (s); -inf: none (a reset)
    theta: np.ndarray  # (B, N) the estimated acceleration authority (1: the nominal model)
    det: np.ndarray  # (B, N) int: the vehicle id a follower is on a detour round; -1: none
    det_t: np.ndarray  # (B, N) when that detour began (s)
    stall: np.ndarray  # (B, N) how long the follower has been stalled against a vehicle (s)
    side: np.ndarray  # (B, N) the side of the next detour: +1 right-hand, -1 left
    msg: np.ndarray  # (B, N, 6) the last message the follower has used (the leader by message)
    msg_t: np.ndarray  # (B, N) its send time (s); -inf: none
    msg_a: np.ndarray  # (B, N) the acceleration its dead reckoning missed by at the message after it (m/s^2)


def filter_state(B: int, N: int) -> FilterState:
    return FilterState(np.zeros((B, N, N + 1, 2)), np.full((B, N, N + 1), -np.inf), np.zeros((B, N)),
                       np.zeros((B, N, 3)), np.full((B, N), -np.inf), np.ones((B, N)), np.full((B, N), -1, np.int64),
                       np.zeros((B, N)), np.zeros((B, N)), np.ones((B, N)), np.zeros((B, N, 6)),
                       np.full((B, N), -np.inf), np.zeros((B, N)))  # fmt: skip


def reset_filter_state(st: FilterState, idx) -> None:
    """Forget everything of the envs idx (a new episode)."""
    st.t[idx] = -np.inf
    st.own_t[idx] = -np.inf
    st.theta[idx] = 1.0
    st.det[idx] = -1
    st.stall[idx] = 0.0
    st.side[idx] = 1.0
    st.msg_t[idx] = -np.inf
    st.msg_a[idx] = 0.0


# the kernel's message arguments when there is no message row: typed like the real ones, never indexed (no
# per-step allocation)
_NO_MESSAGES = (np.zeros((1, 1, 6)), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1), bool))
_NO_PLAN = (np.zeros((1, 1, 6)), np.zeros(1, np.int64), 0)
_NO_SHADOWS = (np.zeros((1, 1, 6)), np.full((1, 1), -np.inf))


def filter_commands(u_in, y, t, nb_obs, nb_id, st, estimate, dt, rec: SafetyRec, plant, active, corr,
                    infeasible, adapt=False, aux=None, messages=None, plan=None, shadows=None) -> None:  # fmt: skip
    """:func:`_filter` on every env; large batches on every numba thread (same result). ``adapt``: estimate each
    follower's acceleration authority from its response to the last period's thrust, from ``aux`` (B, N + 1, >= 6),
    the world's record of that period (forces in columns 3-5). ``messages``: (msg, msg_sent_t, msg_age, have_msg) of
    :class:`auvform_env.sensing.Sensed` to add the leader dead-reckoned from its last message (module
    docstring, "Leader by message"); None: no such row. ``plan``: (plan (B, P, 6), steps (B,) int, n) to take the
    leader's row from its launch plan for the first n <= P periods, and the backup's prediction of it from the
    plan's positions ahead (module docstring, "Launch plan"). ``shadows``: (y (B, R, 6), sent (B, R)) of
    :class:`auvform_env.launch.LeaderShadows`, to predict the leader by message under its autopilot (with
    ``messages``; None: under its message's constant twist)."""
    B, N = u_in.shape[0], u_in.shape[1]
    threads = get_num_threads() if B >= PARALLEL_MIN_ENVS else 1
    if aux is None:
        aux, adapt = np.zeros((B, N + 1, 6)), False
    use_msg = messages is not None
    msg, msg_sent, msg_age, have_msg = messages if use_msg else _NO_MESSAGES  # never read when not use_msg
    use_plan = plan is not None
    plan_rows, steps, plan_use = plan if use_plan else _NO_PLAN
    use_sh = use_msg and shadows is not None
    sh_y, sh_sent = shadows if use_sh else _NO_SHADOWS
    (_filter_parallel if threads > 1 else _filter_serial)(u_in, y, t, nb_obs, nb_id, st, bool(estimate), bool(adapt),
                                                          aux, float(dt), rec, plant, active, corr, infeasible, msg,
                                                          msg_sent, msg_age, have_msg, use_msg, sh_y, sh_sent, use_sh,
                                                          plan_rows, steps, int(plan_use), use_plan,
                                                          threads)  # fmt: skip


__all__ = ["SAFETY_FILTERS", "ADAPT_AUTHORITY", "CBFParams", "SafetyRec", "safety_rec", "qp2", "solve_qp2",
           "FilterState", "filter_state", "reset_filter_state", "filter_commands", "backup_command"]
