"""Analytic follower controllers: the paper's Lyapunov formation law and its three-input variant."""

from .closed_loop import simulate, simulate_batch
from .lyapunov import LAWS

__all__ = ["simulate", "simulate_batch", "LAWS"]
