"""The paper's follower formation law (Eqs. 27-28) and the three-input variant (ERRATA row 27).

Both are written once on scalar components (``jitable``) so that the same source drives the
continuous-time closed loop of :mod:`baselines.closed_loop` and, batched over numpy
arrays, the observation-driven brains of the environments.

Notation of :mod:`auvform_env.formation`; gamma = (g1, g2, g3) are Table II's formation
gains (printed beta_i there).
"""

from __future__ import annotations

from auvform_env._jit import jitable

LAW_PAPER, LAW_THREE_INPUT = 0, 1
LAWS = {"paper": LAW_PAPER, "three-input": LAW_THREE_INPUT}


def law_code(name: str) -> int:
    if name not in LAWS:
        raise ValueError(f"law must be one of {sorted(LAWS)}, got {name!r}")
    return LAWS[name]


@jitable
def follower_law(law, ex, ey, ephi, l1, l2, r, g1, g2, g3, a):
    """Follower velocity command V_i = (u_i, v_i, r_i) and the heading-reference rate.

    ``law == LAW_PAPER`` - Eq. 27, unicycle-type (sway unused):
        u_i = L1 + g1 e_x,  v_i = 0,  r_i = (L2 + g2 e_y + g3 e_phi)/a,
    with e_phi = phi_i^d - phi_i measured against an *internal* heading reference whose
    rate is Eq. 28, r_i^d = (L2 + 2 g2 e_y)/a (integrated from phi_i^d(0) = phi(0)).
    Then e' = [-g1, r_i, 0; -r_i, -g2, -g3; 0, g2/a, -g3/a] e (Eq. 29 with its three sign
    typos corrected) and U2' = -g1 e_x^2 - g2 e_y^2 - (g3^2/g2) e_phi^2 (Eq. 31 corrected).

    ``law == LAW_THREE_INPUT`` - uses the sway input to cancel all of Eq. 26:
        r_i = r + g3 e_phi,  u_i = L1 + r_i e_y + g1 e_x,  v_i = L2 - (a + e_x) r_i + g2 e_y,
    with e_phi = phi - phi_i (phi_i^d = leader heading, Eq. 19), so e' = -diag(g1, g2, g3) e.
    Reading Eq. 27 with e_phi = phi - phi_i instead leaves e_y = -(g3/g2) psi (ERRATA row 27).
    """
    if law == 1:
        rc = r + g3 * ephi
        return l1 + rc * ey + g1 * ex, l2 - (a + ex) * rc + g2 * ey, rc, r
    return l1 + g1 * ex, 0.0 * ex, (l2 + g2 * ey + g3 * ephi) / a, (l2 + 2.0 * g2 * ey) / a


@jitable
def follower_law_rate(law, ex, ey, ephi, dex, dey, dephi, l1, l2, dl1, dl2, r, dr, g1, g2, g3, a):
    """Exact time derivative of :func:`follower_law`'s command, for Eq. 16's V_c'."""
    if law == 1:
        rc = r + g3 * ephi
        drc = dr + g3 * dephi
        return (
            dl1 + drc * ey + rc * dey + g1 * dex,
            dl2 - dex * rc - (a + ex) * drc + g2 * dey,
            drc,
        )
    return dl1 + g1 * dex, 0.0 * dex, (dl2 + g2 * dey + g3 * dephi) / a
