"""Leader-follower formation geometry, Eqs. 18-26 (with the ERRATA corrections).

Names (Fig. 2): the leader's reference point P = (x, y) with heading phi and body velocities
(u, v, r); follower i has reference point P_i = (x_i, y_i), heading phi_i and body velocities
(u_i, v_i, r_i), and a control point C_i = P_i + a (cos phi_i, sin phi_i) a distance ``a``
ahead. rho_i, phi_i (written ``rho``, ``bearing``) are the measured distance and bearing of
C_i from P in the leader frame; rho_d, phi_d (``rho_d``, ``phi_d``) the desired slot.
psi = phi - phi_i is the heading difference, beta = phi_d + psi the slot bearing seen from
the follower frame, and Om = r + d(phi_d)/dt the earth-frame rate of the slot direction.

Slots: phi_d(t) = phibar + omega_s t - kappa * phi. ``kappa = 0`` is a slot fixed in the
leader frame (Formations 1, 2, 4, 5); ``kappa = 1`` is Table II's Formation 3,
phi_d = phibar - theta_r with theta_r the leader heading, i.e. a slot fixed in the earth
frame ("paths extended in horizontal and vertical directions"); ``omega_s`` spins a slot.
"""

from __future__ import annotations

import numpy as np

from ._jit import jitable
from .dynamics import jit_wrap_angle


@jitable
def slot(phibar, kappa, omega_s, t, phi, r):
    """phi_d and its rate d(phi_d)/dt for phi_d = phibar + omega_s t - kappa phi (Table II)."""
    return phibar + omega_s * t - kappa * phi, omega_s - kappa * r


@jitable
def measured_slot(x, y, phi, xi, yi, phii, a):
    """Eqs. 20-21: measured (rho_i, phi_i) of C_i relative to P, in the leader frame.

    Eq. 21 is printed with tan^-1(rho_iy / rho_ix), which loses the quadrant; the form
    here, atan2(rho_iy, rho_ix) - phi + pi, is the quadrant-correct one (ERRATA row 21).
    """
    rho_x = x - xi - a * np.cos(phii)
    rho_y = y - yi - a * np.sin(phii)
    rho = np.sqrt(rho_x * rho_x + rho_y * rho_y)
    bearing = jit_wrap_angle(np.arctan2(rho_y, rho_x) - phi + np.pi)
    return rho, bearing


@jitable
def desired_pose(x, y, phi, phii, rho_d, phi_d, a):
    """Eq. 19: the desired follower reference point (x_i^d, y_i^d) for follower heading phi_i."""
    return (
        x + rho_d * np.cos(phi_d + phi) - a * np.cos(phii),
        y + rho_d * np.sin(phi_d + phi) - a * np.sin(phii),
    )


@jitable
def formation_error(x, y, phi, xi, yi, phii, phi_ref, rho_d, phi_d, a):
    """Eq. 24 (corrected): e_i = T(phi_i) (xi_i^d - xi_i), with the *measured* rho_i.

    e_x = rho_d cos(phi_d + psi) - rho_i cos(alpha_i), e_y = rho_d sin(phi_d + psi) - rho_i sin(alpha_i),
    alpha_i = phi_i + psi, i.e. the follower-frame vector from C_i to its slot C_i^d. The
    printed Eq. 24 uses rho_d in both terms and so vanishes for any rho_i once phi_i = phi_i^d
    (ERRATA row 24). e_phi = phi_ref - phi_i (wrapped), phi_ref being phi_i^d: the leader
    heading (Eq. 19) or the internal heading reference of Eq. 28.
    """
    return formation_error_cs(
        x, y, xi, yi, phii, np.cos(phi_d + phi), np.sin(phi_d + phi), np.cos(phii), np.sin(phii), phi_ref, rho_d, a
    )


@jitable
def formation_error_cs(x, y, xi, yi, phii, c_slot, s_slot, c_i, s_i, phi_ref, rho_d, a):
    """Eq. 24 (corrected, see :func:`formation_error`) with its trigonometry supplied.

    c_slot, s_slot = cos, sin(phi_d + phi) and c_i, s_i = cos, sin(phi_i): a caller holding the
    leader's cos/sin gets the first pair by angle-sum products instead of two more trig calls.
    """
    dx = x + rho_d * c_slot - xi - a * c_i
    dy = y + rho_d * s_slot - yi - a * s_i
    return c_i * dx + s_i * dy, -s_i * dx + c_i * dy, jit_wrap_angle(phi_ref - phii)


@jitable
def leader_feedforward(psi, beta, u, v, om, rho_d):
    """L1, L2: the follower-frame velocity of the slot point C_i^d (leader column of Eq. 26).

    L1 = cos(psi) u - sin(psi) v - rho_d sin(beta) Om,  L2 = sin(psi) u + cos(psi) v + rho_d cos(beta) Om,
    with Om = r + d(phi_d)/dt (ERRATA row 26, leader matrix: add the slot rate for a
    time-varying slot).
    """
    cp = np.cos(psi)
    sp = np.sin(psi)
    return cp * u - sp * v - rho_d * np.sin(beta) * om, sp * u + cp * v + rho_d * np.cos(beta) * om


@jitable
def leader_feedforward_rate(psi, beta, u, v, om, du, dv, dom, dpsi, dbeta, rho_d):
    """Time derivative of (L1, L2) along the motion: psi' = r - r_i, beta' = Om - r_i."""
    cp = np.cos(psi)
    sp = np.sin(psi)
    cb = np.cos(beta)
    sb = np.sin(beta)
    dl1 = cp * du - sp * dv - dpsi * (sp * u + cp * v) - rho_d * (cb * dbeta * om + sb * dom)
    dl2 = sp * du + cp * dv + dpsi * (cp * u - sp * v) + rho_d * (cb * dom - sb * dbeta * om)
    return dl1, dl2


@jitable
def formation_error_rate(ex, ey, l1, l2, ui, vi, ri, phi_ref_dot, a):
    """Eq. 26 (corrected): de_i/dt for actual follower velocities (u_i, v_i, r_i).

    de_x = L1 - u_i + e_y r_i,  de_y = L2 - v_i - (a + e_x) r_i,  de_phi = phi_ref' - r_i.
    Printed follower matrix [-1, -sin 2a, e_y; 0, cos 2a, -(a+e_x); 0, 0, -1] is off by O(1)
    against finite differences; the product rule of Eq. 25 (dT/dt (xi^d - xi) + T (xi^d' - xi'))
    gives [-1, 0, e_y; 0, -1, -(a + e_x); 0, 0, -1] (ERRATA rows 25-26).
    """
    return l1 - ui + ey * ri, l2 - vi - (a + ex) * ri, phi_ref_dot - ri


@jitable
def u2(ex, ey, ephi, w_phi):
    """Eq. 30: U2 = (e_x^2 + e_y^2)/2 + w_phi e_phi^2 with w_phi = a gamma_3 / (2 gamma_2) (pack.GainsRec.w_phi)."""
    return 0.5 * (ex * ex + ey * ey) + w_phi * ephi * ephi


def formation_lyapunov(ex, ey, ephi, gamma, a):
    """Eq. 30 for gamma = (gamma_1, gamma_2, gamma_3), P-C distance a: :func:`u2`, w_phi = a gamma_3 / (2 gamma_2)."""
    return u2(ex, ey, ephi, a * gamma[2] / (2.0 * gamma[1]))


def slot_points(x, y, phi, slots, t):
    """The slot points C_i^d = P + rho_d (cos, sin)(phi_d + phi) (Eq. 19) of slots (..., N, 4) = (rho_d,
    phibar, kappa, omega_s) for a leader at (x, y, phi) at time t (each broadcast against the slot axis).
    Returns (..., N, 2)."""
    slots = np.asarray(slots, dtype=float)
    rho, bar, kap, om = (slots[..., k] for k in range(4))
    phi_d, _ = slot(bar, kap, om, t, phi, 0.0)
    ang = phi_d + phi
    return np.stack([x + rho * np.cos(ang), y + rho * np.sin(ang)], axis=-1)
