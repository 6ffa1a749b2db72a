"""The training engines: a name -> the module whose ``train`` runs a :class:`~agents.train.TrainConfig` there.

An engine module defines ``train(cfg, resume=False, step_hook=None, export=True) -> out_dir``, writing the same
run directory on every engine (``config.json``, ``curve.csv`` from :func:`agents.engines.common.held_out_eval`,
``policy.npz`` in the :mod:`agents.policy` format), and optionally ``check(cfg, resume)``, which raises
(ValueError / OSError, one line) when the engine's own files of the run are not there (a checkpoint to resume, a
run to start from), so that the command line finds them before any work. It is imported only when a run asks for
that engine, so that ``auvform train --help`` and the other engines need none of its packages; :func:`load`
imports it and the packages it :attr:`Engine.requires` before any work starts, and an engine whose packages are
missing is a one-line user error naming the pip extra that provides them.

Adding an engine is one :class:`Engine` entry here and its module (see :mod:`agents.engines.sb3`).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass


class EngineUnavailable(ValueError):
    """The engine's packages or module cannot be imported here: a one-line user error."""


@dataclass(frozen=True)
class Engine:
    name: str
    module: str
    """the engine's module (defines train, optionally check)"""
    requires: tuple
    """modules the engine needs (imported by :func:`load`, so that a missing one is found before any work)"""
    extra: str
    """the pip extra of auvform that installs them"""


ENGINES = {
    e.name: e
    for e in (
        Engine("sb3", "agents.engines.sb3", ("torch", "stable_baselines3"), "rl"),
        Engine("rllib", "agents.engines.rllib", ("ray.rllib",), "rllib"),
    )
}


def load(name: str):
    """The module of engine ``name``; EngineUnavailable (one line) when it cannot run here."""
    if name not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {name!r}")
    engine = ENGINES[name]
    try:
        for required in engine.requires:
            importlib.import_module(required)
        return importlib.import_module(engine.module)
    except ImportError as exc:
        raise EngineUnavailable(f"engine {name} needs the {engine.extra} extra "
                                f'(pip install "auvform[{engine.extra}]"): {exc}') from exc  # fmt: skip
