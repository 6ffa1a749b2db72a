"""Frame renderer for the environments: draws a :meth:`FormationBatch.snapshot`.

matplotlib is imported lazily, so the environments import without it being loaded.
"""

from __future__ import annotations

import numpy as np


class RenderMixin:
    """render()/close() of the single-batch envs: draws env 0 of ``self.batch`` (None in human mode)."""

    _renderer = None

    def render(self):
        if self.render_mode is None:
            import gymnasium

            gymnasium.logger.warn("render() called without a render_mode")
            return None
        if not self.batch._started:
            raise RuntimeError("render() called before reset(): there is nothing to draw yet")
        if self._renderer is None:
            self._renderer = FrameRenderer(human=self.render_mode == "human")
        frame = self._renderer.draw(self.batch.snapshot(0))
        return None if self.render_mode == "human" else frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class FrameRenderer:
    def __init__(self, human=False, size=(6, 6), dpi=80):
        import matplotlib

        if not human:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        self._plt = plt
        self.human = human
        self.fig, self.ax = plt.subplots(figsize=size, dpi=dpi)
        self._trail = []

    def draw(self, snap: dict):
        ax = self.ax
        ax.clear()
        poses, slots, path = snap["poses"], snap["slots"], snap["path"]
        self._trail.append(poses[:, :2].copy())
        if snap["t"] == 0.0:
            self._trail = [poses[:, :2].copy()]
        trail = np.array(self._trail)
        ax.plot(path[:, 0], path[:, 1], color="green", lw=1, label="reference")
        ax.plot(trail[:, 0, 0], trail[:, 0, 1], color="magenta", lw=1)
        for j in range(1, poses.shape[0]):
            ax.plot(trail[:, j, 0], trail[:, j, 1], color="tab:blue", lw=0.8)
            ax.plot([poses[0, 0], poses[j, 0]], [poses[0, 1], poses[j, 1]], color="red", lw=0.8)
        ax.scatter(slots[:, 0], slots[:, 1], marker="x", color="red", s=25, label="slots")
        for j, (x, y, phi) in enumerate(poses):
            c = "magenta" if j == 0 else "tab:blue"
            ax.arrow(x, y, 0.8 * np.cos(phi), 0.8 * np.sin(phi), head_width=0.35, color=c, length_includes_head=True)
        ax.set_aspect("equal")
        # the path with a 6 m margin, grown to keep every vehicle, trail and slot in view (F2-2 starts ~20 m off)
        pts = np.concatenate([trail.reshape(-1, 2), slots])
        lo = np.minimum(path.min(0) - 6, pts.min(0) - 2)
        hi = np.maximum(path.max(0) + 6, pts.max(0) + 2)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_title(f"t = {snap['t']:.2f} s")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        self.fig.canvas.draw()
        frame = np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
        if self.human:
            self._plt.pause(0.001)
        return frame

    def close(self):
        self._plt.close(self.fig)


def save_gif(frames, path, fps=10):
    """Write RGB frames (list of HxWx3 uint8) to an animated GIF with matplotlib's Pillow writer."""
    from PIL import Image

    imgs = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    imgs[0].save(path, save_all=True, append_images=imgs[1:], duration=int(1000 / fps), loop=0)
    return path
