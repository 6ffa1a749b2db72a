"""Paper-style figures (Figs. 4-7 of Khalaji & Zahedifar) from a recorded :class:`Trajectory`.

matplotlib is imported lazily inside the functions (the Agg backend is chosen when there is no
display), so importing the environment never needs it.

Colours follow Section 6: reference path green, leader magenta, followers blue, formation red.
Starting from rest the printed gains produce a violent first-instant transient (commands of
~200 m/s, forces of hundreds of kN, see ERRATA) that would flatten every steady curve to a line.
So Figs. 5-7 scale each y axis to the steady part of the signal (after the transient, never
narrower than a floor such as +-0.1 m for errors) and, when the transient is clipped, say so in
the panel title (peak value and time) and show the first instants, full scale, in an inset
placed in headroom above the steady curves.
"""

from __future__ import annotations

import os
import sys

import numpy as np

GREEN, MAGENTA, BLUE, RED = "tab:green", "m", "tab:blue", "tab:red"
COMPONENT_COLOURS = ("tab:blue", "tab:orange", "tab:green")
FIGURE_FILES = ("fig4_trajectories.png", "fig5_errors.png", "fig6_commands.png", "fig7_forces.png")


def _pyplot():
    """matplotlib.pyplot, on the Agg backend when no display is available."""
    import matplotlib

    headless = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if headless and "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _vehicle_labels(n_vehicles: int) -> list[str]:
    return ["leader"] + [f"follower {i}" for i in range(n_vehicles - 1)]


def _title(traj) -> str:
    info = traj.info or {}
    bits = [traj.scenario, traj.controller]
    if info.get("limits"):
        bits.append(f"limits {info['limits']}")
    return ", ".join(str(b) for b in bits)


def _transient_end(traj, tol: float = 0.05) -> float:
    """End of the start-up transient (s): 1.5 x the time by which every vehicle has first come within ``tol``.

    First passage, not settling: a later disturbance must not stretch the start-up window. Bounded to
    [min(1 s, span/4), span/3]; a tenth of the run when some vehicle never comes within ``tol``.
    """
    t = np.asarray(traj.t, float)
    span = float(t[-1] - t[0]) if t.size > 1 else 1.0
    inside = traj.position_error() < tol  # (T, V); NaN counts as outside
    if t.size and inside.any(axis=0).all():
        end = 1.5 * float(t[inside.argmax(axis=0)].max() - t[0])
    else:
        end = 0.1 * span
    return float(np.clip(end, min(1.0, span / 4), span / 3))


def fmt_si(x: float, unit: str = "", sep: str = " ") -> str:
    """3 significant digits with a k/M prefix: fmt_si(66763, "N") -> '66.8 kN'; sep="" -> '66.8k'."""
    ax = abs(x)
    for div, prefix in ((1e6, "M"), (1e3, "k")):
        if ax >= div:
            return f"{x / div:.3g}{sep}{prefix}{unit}"
    return f"{x:.3g}{sep}{unit}".rstrip()


def plot_trajectories(traj, ax=None, every_s: float = 5.0, show_slots: bool = False):
    """Fig. 4: paths in the x-y plane, formation drawn as red leader-follower lines every ``every_s`` s.

    Reference green, leader magenta, followers blue; circles mark the start, triangles the end.
    ``show_slots`` also draws the desired control points C_i^d (dotted). Returns the axes.
    """
    plt = _pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(7.0, 7.0))
    t = np.asarray(traj.t, float)
    P = np.asarray(traj.poses, float)
    n_veh = P.shape[1]
    # dashed and on top: the leader tracks it so closely that a solid line would hide beneath
    ax.plot(traj.ref[:, 0], traj.ref[:, 1], "--", color=GREEN, lw=1.3, label="reference path", zorder=3.5)
    # formation lines at regular times (finite samples only)
    if every_s and every_s > 0 and t.size > 1:
        dt = float(np.median(np.diff(t)))
        step = max(1, int(round(every_s / dt)))
        for k in range(0, t.size, step):
            for j in range(1, n_veh):
                seg = P[k, [0, j], :2]
                if np.all(np.isfinite(seg)):
                    ax.plot(seg[:, 0], seg[:, 1], color=RED, lw=0.9, alpha=0.8, zorder=2)
            ok = np.all(np.isfinite(P[k, :, :2]), axis=1)
            ax.plot(P[k, ok, 0], P[k, ok, 1], ".", color="k", ms=3, zorder=4)
        ax.plot([], [], color=RED, lw=0.9, label=f"formation every {every_s:g} s")
    if show_slots:
        C = traj.slot_points()
        for j in range(C.shape[1]):
            ax.plot(C[:, j, 0], C[:, j, 1], ":", color="0.4", lw=0.8, label="desired slots" if j == 0 else None)
    for j in range(n_veh):
        colour = MAGENTA if j == 0 else BLUE
        lab = "leader" if j == 0 else ("followers" if j == 1 else None)
        ax.plot(P[:, j, 0], P[:, j, 1], color=colour, lw=1.3 if j == 0 else 1.0, label=lab, zorder=3)
        fin = np.flatnonzero(np.all(np.isfinite(P[:, j, :2]), axis=1))
        if fin.size:
            ax.plot(*P[fin[0], j, :2], "o", color=colour, ms=6, mfc="white", mew=1.5, zorder=5)
            ax.plot(*P[fin[-1], j, :2], "^", color=colour, ms=6, zorder=5)
    ax.plot([], [], "o", color="k", mfc="white", label="start")
    ax.plot([], [], "^", color="k", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    title = f"Trajectories ({_title(traj)})"
    if traj.diverged_time is not None:
        title += f"\ndiverged at t = {traj.diverged_time:.2f} s"
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8, framealpha=0.8)
    return ax


INSET_BOX = (0.30, 0.55, 0.68, 0.35)  # axes fraction: the headroom above the steady curves


def _inset(ax, t, ys, colours, t_end):
    """Inset in the headroom of ``ax`` showing t <= t_end of the curves ``ys`` at full scale."""
    sel = t <= t_end
    if sel.sum() < 2:
        return None
    ins = ax.inset_axes(list(INSET_BOX))
    for y, c in zip(ys, colours):
        ins.plot(t[sel], y[sel], color=c, lw=0.9)
    ins.axhline(0.0, color="0.5", lw=0.5)
    ins.set_xlim(t[sel][0], t[sel][-1])
    ins.tick_params(labelsize=6, pad=1)
    ins.grid(True, alpha=0.3)
    ins.set_title(f"first {t_end:.2g} s, full scale", fontsize=6, pad=1.5)
    ins.yaxis.get_offset_text().set_fontsize(6)
    ins.set_facecolor((1.0, 1.0, 1.0, 0.92))
    return ins


def _robust_limits(t, ys, t_tr, floor):
    """Steady-part y-limits (lo, hi) of the curves ``ys`` and their full range (lo, hi).

    The steady part is t >= t_tr, widened to include 0 and at least +-``floor``, padded by 12 %.
    The first item is None when clipping is not worth it (full range within 1.5 x the steady one),
    the second None when there is no finite sample.
    """
    y = np.stack([np.asarray(v, float) for v in ys])
    fin = np.isfinite(y)
    if not fin.any():
        return None, None
    full = (float(np.min(y[fin])), float(np.max(y[fin])))
    steady = fin & (t >= t_tr)[None, :]
    if steady.sum() < 2:
        return None, full
    lo, hi = min(float(np.min(y[steady])), -floor, 0.0), max(float(np.max(y[steady])), floor, 0.0)
    if full[0] >= lo and full[1] <= hi:
        return None, full
    pad = 0.12 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    if full[1] - full[0] <= 1.5 * (hi - lo):
        return None, full
    return (lo, hi), full


def _peak_note(t, ys, names, units):
    """'peak |name| = value at t = ...' for the largest finite sample among the curves ``ys``."""
    best = (-1.0, 0, 0)
    for i, y in enumerate(ys):
        a = np.where(np.isfinite(y), np.abs(y), -1.0)
        k = int(np.argmax(a))
        if a[k] > best[0]:
            best = (float(a[k]), i, k)
    _, i, k = best
    return f"clipped: peak {names[i]} = {fmt_si(float(ys[i][k]), units[i])} at t = {t[k]:.2f} s"


def _clip_with_inset(ax, t, ys, colours, t_tr, floor, names, units):
    """Scale ``ax`` to the steady part; if the transient is clipped, inset it and return a note."""
    lim, _ = _robust_limits(t, ys, t_tr, floor)
    if lim is None:
        return ""
    lo, hi = lim
    ax.set_ylim(lo, hi + 0.85 * (hi - lo))  # headroom for the inset
    _inset(ax, t, ys, colours, t_tr)
    return _peak_note(t, ys, names, units)


def _break_wraps(angle):
    """Copy of a wrapped angle with NaN at the (-pi, pi] wrap jumps, so no vertical lines are drawn."""
    y = np.array(angle, float)
    jump = np.flatnonzero(np.abs(np.diff(y)) > np.pi)
    y[jump + 1] = np.nan
    return y


def plot_errors(traj, axes=None, settle_tol: float = 0.05):
    """Fig. 5: per vehicle, the leader's (x - x_d, y - y_d, phi - phi_d) and the followers' (e_x, e_y, e_phi).

    One panel per vehicle over the whole run, dotted lines at +-``settle_tol``. When the start-up
    transient dwarfs the rest, the panel is scaled to the steady part (at least +-2 ``settle_tol``)
    and an inset shows the transient at full scale. Returns the array of axes.
    """
    plt = _pyplot()
    t = np.asarray(traj.t, float)
    E = np.asarray(traj.errors, float)
    n_veh = E.shape[1]
    if axes is None:
        _, axes = plt.subplots(n_veh, 1, figsize=(10.0, 2.6 * n_veh + 0.6), sharex=True, squeeze=False)
        axes = axes[:, 0]
    t_tr = _transient_end(traj, settle_tol)
    names = _vehicle_labels(n_veh)
    for j, ax in enumerate(axes):
        if j == 0:
            labs, short = ("x - x_d (m)", "y - y_d (m)", "phi - phi_d (rad)"), ("x - x_d", "y - y_d", "phi - phi_d")
        else:
            labs, short = ("e_x (m)", "e_y (m)", "e_phi (rad)"), ("e_x", "e_y", "e_phi")
        ys = [E[:, j, 0], E[:, j, 1], _break_wraps(E[:, j, 2])]
        for k in range(3):  # heading drawn beneath the position errors
            ax.plot(t, ys[k], color=COMPONENT_COLOURS[k], lw=1.0, label=labs[k], zorder=2.2 if k < 2 else 2.0)
        ax.axhline(0.0, color="0.5", lw=0.5)
        for s in (-settle_tol, settle_tol):
            ax.axhline(s, color="0.3", lw=0.6, ls=":")
        note = _clip_with_inset(ax, t, ys, COMPONENT_COLOURS, t_tr, 2 * settle_tol, short, ("m", "m", "rad"))
        ax.set_ylabel(names[j])
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=7, ncol=1, framealpha=0.85)
        if note:
            ax.set_title(f"{names[j]} ({note}; dotted: +-{settle_tol:g} m)", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig = axes[0].figure
    fig.suptitle(f"Tracking and formation errors ({_title(traj)})")
    return axes


def _component_grid(traj, data, comp_labels, units, floors, title, axes=None):
    plt = _pyplot()
    t = np.asarray(traj.t, float)
    n_veh = data.shape[1]
    if axes is None:
        _, axes = plt.subplots(
            n_veh, 3, figsize=(14.0, 2.5 * n_veh + 0.9), sharex=True, squeeze=False, constrained_layout=True
        )
    t_tr = _transient_end(traj)
    names = _vehicle_labels(n_veh)
    for j in range(n_veh):
        for k in range(3):
            ax = axes[j, k]
            y = data[:, j, k]
            ax.plot(t, y, color=COMPONENT_COLOURS[k], lw=0.9)
            ax.axhline(0.0, color="0.5", lw=0.5)
            ax.grid(True, alpha=0.3)
            note = _clip_with_inset(ax, t, [y], [COMPONENT_COLOURS[k]], t_tr, floors[k], [comp_labels[k]], [units[k]])
            if not np.isfinite(y).any():
                note = "no data"
            ax.set_title(f"{names[j]}: {comp_labels[k]}" + (f"  ({note})" if note else ""), fontsize=8)
            if k == 0:
                ax.set_ylabel(names[j])
    for k in range(3):
        axes[-1, k].set_xlabel("t (s)")
        axes[0, k].annotate(
            f"{comp_labels[k]} ({units[k]})",
            xy=(0.5, 1.0),
            xytext=(0, 16),
            xycoords="axes fraction",
            textcoords="offset points",
            ha="center",
            fontsize=10,
            fontweight="bold",
        )
    axes[0, 0].figure.suptitle(f"{title} ({_title(traj)})")
    return axes


def plot_commands(traj, axes=None):
    """Fig. 6: kinematic control inputs (velocity commands u, v, r) of every vehicle.

    Grid of vehicles x (u, v, r); y axes scaled to the steady part, clipped transients noted in
    the panel title and shown full scale in an inset. Returns the (N+1, 3) axes.
    """
    return _component_grid(
        traj,
        np.asarray(traj.commands, float),
        ("u_c", "v_c", "r_c"),
        ("m/s", "m/s", "rad/s"),
        (0.05, 0.05, 0.01),
        "Kinematic control inputs",
        axes,
    )


def plot_forces(traj, axes=None):
    """Fig. 7: dynamic control inputs F_u, F_v, tau_r of every vehicle (same layout as Fig. 6)."""
    return _component_grid(
        traj,
        np.asarray(traj.forces, float),
        ("F_u", "F_v", "tau_r"),
        ("N", "N", "N m"),
        (1.0, 1.0, 1.0),
        "Dynamic control inputs",
        axes,
    )


def save_paper_figures(traj, out_dir, every_s: float = 5.0, dpi: int = 110) -> list:
    """Write fig4_trajectories.png, fig5_errors.png, fig6_commands.png, fig7_forces.png; return their paths."""
    plt = _pyplot()
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    makers = (
        lambda: plot_trajectories(traj, every_s=every_s).figure,
        lambda: plot_errors(traj)[0].figure,
        lambda: plot_commands(traj)[0, 0].figure,
        lambda: plot_forces(traj)[0, 0].figure,
    )
    for name, make in zip(FIGURE_FILES, makers):
        fig = make()
        path = os.path.join(out_dir, name)
        if not fig.get_constrained_layout():
            fig.tight_layout()
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


__all__ = ["plot_trajectories", "plot_errors", "plot_commands", "plot_forces", "save_paper_figures", "FIGURE_FILES"]
