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
