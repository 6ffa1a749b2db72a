"""The leader's tracking autopilot (Eqs. 3-10) and the velocity loop (Eq. 16).

The leader is part of the world: it tracks the scenario's reference path with the paper's
kinematic law, and every vehicle that receives a velocity command V_c = (u_c, v_c, r_c)
turns it into forces with the feedback-linearising loop of Eq. 16.
"""

from __future__ import annotations

import numpy as np

from ._jit import inlined
from .dynamics import body_accel, jit_wrap_angle

# Eq. 10 yaw-rate maps (see leader_kinematic_law).
RMAP_EXACT, RMAP_PRINTED, RMAP_ROBUST = 0, 1, 2
RMAPS = {"exact": RMAP_EXACT, "printed": RMAP_PRINTED, "robust": RMAP_ROBUST}


@inlined
def tracking_error(x, y, phi, x_d, y_d, phi_d):
    """Eqs. 3-5: e = T(phi_d) (q - q_d), with e3 wrapped to (-pi, pi]."""
    c = np.cos(phi_d)
    s = np.sin(phi_d)
    dx = x - x_d
    dy = y - y_d
    e3 = jit_wrap_angle(phi - phi_d)
    return c * dx + s * dy, -s * dx + c * dy, e3


@inlined
def tracking_error_rate(e1, e2, e3, u, v, r, u_d, r_d):
    """Eq. 7 with v_d = 0 (phi_d is the path tangent, so the reference has no sway)."""
    c3 = np.cos(e3)
    s3 = np.sin(e3)
    return r_d * e2 + u * c3 - v * s3 - u_d, -r_d * e1 + u * s3 + v * c3, r - r_d


@inlined
def leader_kinematic_law(e1, e2, e3, de1, de2, de3, u_d, r_d, du_d, dr_d, k1, k2, k3, rmap):
    """Eqs. 8-10 (corrected): the leader's velocity command V_c and its exact time derivative.

    z = (e1, e2, tan e3). Eq. 9 with the sign of Omega2 corrected (ERRATA row 9):
        Omega1 = -|u_d| (k1 z1 + k2 z2 z3),  Omega2 = -|u_d| (k2 z2 - k1 z1 z3),
        Omega3 = -(k2/k3) z2 u_d - |u_d| z3.
    Printed "+ k1 z1 z3" breaks the second square of Eq. 14: U1 can grow.
    Eq. 10: u_c = (Omega1 + u_d)/cos e3, v_c = Omega2/cos e3, and for r_c three maps:
        exact   r_c = r_d + Omega3 cos^2 e3    (the true inverse of Omega3 = dz3/dt)
        printed r_c = r_d + Omega3
        robust  r_c = r_d - (k2/k3) u_d e2 cos^2 e3 - |u_d| tan e3   (default)
    With k1 = k2 = k the exact map gives U1' = -|u_d| [k^2 (z1^2 + z2^2)(1 + z3^2) + k3 z3^2]
    (Eq. 14 corrected); the robust map adds -k3 |u_d| z3^4, i.e. it keeps Eq. 14's certificate
    *and* more yaw authority as e3 -> pi/2, which is why it survives the Section 6
    disturbance case where the exact inverse loses the yaw loop (ERRATA, disturbance case).

    Returns u_c, v_c, r_c and their derivatives (needed by Eq. 16), given the error rates.
    """
    c3 = np.cos(e3)
    s3 = np.sin(e3)
    ic3 = 1.0 / c3  # one division, reused (the compiled env is bound by divisions)
    z3 = s3 * ic3
    dz3 = de3 * ic3 * ic3
    aud = np.abs(u_d)
    sgn = np.sign(u_d)
    daud = sgn * du_d
    p1 = k1 * e1 + k2 * e2 * z3
    p2 = k2 * e2 - k1 * e1 * z3
    om1 = -aud * p1
    om2 = -aud * p2
    dom1 = -daud * p1 - aud * (k1 * de1 + k2 * (de2 * z3 + e2 * dz3))
    dom2 = -daud * p2 - aud * (k2 * de2 - k1 * (de1 * z3 + e1 * dz3))
    uc = (om1 + u_d) * ic3
    vc = om2 * ic3
    duc = (dom1 + du_d) * ic3 + (om1 + u_d) * s3 * de3 * ic3 * ic3
    dvc = dom2 * ic3 + om2 * s3 * de3 * ic3 * ic3
    om3 = -(k2 / k3) * e2 * u_d - aud * z3
    dom3 = -(k2 / k3) * (de2 * u_d + e2 * du_d) - daud * z3 - aud * dz3
    if rmap == 0:
        rc = r_d + om3 * c3 * c3
        drc = dr_d + dom3 * c3 * c3 - 2.0 * om3 * c3 * s3 * de3
    elif rmap == 1:
        rc = r_d + om3
        drc = dr_d + dom3
    else:
        q = -(k2 / k3) * u_d * e2
        dq = -(k2 / k3) * (du_d * e2 + u_d * de2)
        rc = r_d + q * c3 * c3 - aud * z3
        drc = dr_d + dq * c3 * c3 - 2.0 * q * c3 * s3 * de3 - daud * z3 - aud * dz3
    return uc, vc, rc, duc, dvc, drc


@inlined
def leader_recovery_law(e3, de3, r_d, dr_d, k):
    """Heading recovery of the world's leader (not in the paper): stop and turn towards phi_d.

    Eqs. 9-10 divide by cos e3, and z3 = tan e3 identifies e3 with e3 + pi; a leader pushed past
    |e3| = pi/2 (Section 6's disturbance case under the realistic limits, whose 2.5 kN m yaw
    disturbance exceeds the 0.5 kN m yaw limit) settles on tracking the path *backwards*
    (e3 = pi, u = -u_d, U1 = 0). The world therefore switches, while cos e3 is below a threshold,
    to u_c = v_c = 0, r_c = r_d - k e3 (and its exact rate), which brings e3 back inside the
    domain of Eq. 10. Returns the command and its derivative as leader_kinematic_law does.
    """
    return 0.0, 0.0, r_d - k * e3, 0.0, 0.0, dr_d - k * de3


def leader_lyapunov(e1, e2, e3, k):
    """Eq. 11: U1 = (k1 z1^2 + k2 z2^2 + k3 z3^2)/2 with z3 = tan e3."""
    return 0.5 * (k[0] * e1**2 + k[1] * e2**2 + k[2] * np.tan(e3) ** 2)


@inlined
def velocity_loop(u, v, r, uc, vc, rc, duc, dvc, drc, K1, K2, K3, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr):
    """Eq. 16: F = H^-1 (V_c' - gamma + K (V_c - V)), gamma the unforced part of Eq. 2.

    Substituted in Eq. 2 (with the same coefficients) it gives eps' = -K eps for
    eps = V - V_c (Eq. 17). The coefficients passed are the controller's *nominal* ones; in
    the parametric-uncertainty case the plant's differ.
    """
    gu, gv, gr = body_accel(u, v, r, 0.0, 0.0, 0.0, m11, m22, m33, xu, yv, nr, xuu, yvv, nrr)
    return (
        m11 * (duc - gu + K1 * (uc - u)),
        m22 * (dvc - gv + K2 * (vc - v)),
        m33 * (drc - gr + K3 * (rc - r)),
    )


@inlined
def saturate(x, dx, limit):
    """Clip a command to +-limit; its derivative is zero while it is clipped."""
    if x > limit:
        return limit, 0.0
    if x < -limit:
        return -limit, 0.0
    return x, dx
