"""The three rooms import one way only, and the core imports without torch."""

import ast
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _imports(package):
    found = set()
    for f in (ROOT / package).rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                found |= {(f.name, a.name.split(".")[0]) for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add((f.name, node.module.split(".")[0]))
    return found


def test_world_imports_neither_baselines_nor_agents():
    bad = {(f, m) for f, m in _imports("auvform_env") if m in ("baselines", "agents")}
    assert not bad, f"auvform_env must not import baselines/agents: {bad}"


def test_baselines_do_not_import_agents():
    bad = {(f, m) for f, m in _imports("baselines") if m == "agents"}
    assert not bad, f"baselines must not import agents: {bad}"


def test_core_imports_without_torch():
    code = (
        "import sys, auvform_env, baselines, auvform_env.parallel_env, auvform_env.gym_env, baselines.brains\n"
        "import gymnasium as gym\n"
        "e = gym.make('AUVFormation-v0'); e.reset(seed=0)\n"
        "assert 'torch' not in sys.modules, 'torch was imported by the core'\n"
        "assert 'stable_baselines3' not in sys.modules\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_serial_and_parallel_kernels_have_distinct_cache_entries():
    """numba keys its disk cache by qualified name: one shared name made the parallel build run serially."""
    from auvform_env import world

    names = {world.advance.py_func.__qualname__, world.advance_parallel.py_func.__qualname__}
    assert len(names) == 2


def test_parallel_advance_equals_serial_advance():
    import numpy as np

    from auvform_env.batch import FormationBatch
    from auvform_env.config import EnvConfig
    from auvform_env.random_family import RandomSpec
    from auvform_env.world import advance, advance_parallel

    b = FormationBatch(EnvConfig(scenario="random", random=RandomSpec(n_followers=3)), 96)
    b.reset(seed=5)
    a = np.random.default_rng(0).uniform(-3, 3, (96, 3, 3))
    outs = []
    for fn, chunks in ((advance, 1), (advance_parallel, 2), (advance_parallel, 7)):
        y = b.y.copy()
        fn(y, b.t, a, b.world, b.gains, b.plant, b.limits, b.mode, b.h, 4, b.aux.copy(), b._ok.copy(), chunks)
        outs.append(y)
    assert np.array_equal(outs[0], outs[1]) and np.array_equal(outs[0], outs[2])


def test_kernel_cache_dir_follows_the_sources(tmp_path):
    """Editing any kernel source changes the cache directory (no stale cross-module kernels)."""
    import shutil

    from auvform_env import _jit

    for pkg in ("auvform_env", "baselines"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    code = "import sys; sys.path.insert(0, sys.argv[1]); from auvform_env import _jit; print(_jit._source_hash())"
    before = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True).stdout
    assert before.strip() == _jit._source_hash()
    with open(tmp_path / "auvform_env" / "dynamics.py", "a") as fh:
        fh.write("\n# edited\n")
    after = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True).stdout
    assert after.strip() and after != before
