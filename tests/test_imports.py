"""Import hygiene: what each import loads, env registration in either import order, no MuJoCo
needed, no import cycles. Each check runs in a fresh interpreter (``sys.executable -c``)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("stable_baselines3", "gymnasium", "tensorboard", "mujoco")

#: Makes ``mujoco`` and Gymnasium's MuJoCo envs unimportable, as on a machine without the extra.
BLOCK_MUJOCO = textwrap.dedent("""
    import sys

    class _NoMuJoCo:
        def find_spec(self, name, path=None, target=None):
            if name == "mujoco" or name.startswith("mujoco.") or name.startswith("gymnasium.envs.mujoco"):
                raise ImportError(f"No module named {name!r} (blocked by the test)", name=name)
            return None

    sys.meta_path.insert(0, _NoMuJoCo())
""")


def run_python(code: str) -> str:
    """Runs ``code`` in a fresh interpreter from the repository root; returns its stdout."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, (f"exit {proc.returncode}\n--- stdout\n{proc.stdout}\n"
                                  f"--- stderr\n{proc.stderr}")
    return proc.stdout


@pytest.mark.parametrize("module", ["mbrl_agents", "mbrl_agents.control", "mbrl_agents.models"])
def test_light_import_loads_no_sb3_gymnasium_tensorboard_mujoco(module: str) -> None:
    out = run_python(f"""
        import sys
        import {module}
        print(sorted(m for m in sys.modules if m.split(".")[0] in {HEAVY!r}))
    """)
    assert out.strip() == "[]", f"import {module} loaded {out.strip()}"


def test_without_mujoco_the_package_agents_and_other_envs_work_and_ball_paddle_says_what_to_install() -> None:
    out = run_python(BLOCK_MUJOCO + textwrap.dedent("""
        import mbrl_agents
        import gymnasium as gym

        env = gym.make("mbrl/PendulumSwingUp-v0")
        env.reset(seed=0)
        env.step(env.action_space.sample())
        gym.make("mbrl/LinearQuadratic-v0").reset(seed=0)
        try:
            gym.make("mbrl/BallPaddle-v0")
        except ImportError as e:
            print("ERROR:", e)
        else:
            print("NO ERROR")
        # the agents need no MuJoCo either, and the top-level names are lazy
        print("mbrl_agents.agents" in sys.modules, {"ILQR", "LQR", "MBPO", "PETS"} <= set(dir(mbrl_agents)))
        from mbrl_agents import PETS
        print(PETS.__module__, "mujoco" in sys.modules)
    """))
    error, lazy, agent = out.strip().splitlines()
    assert error.startswith("ERROR:") and 'pip install "mbrl_agents[mujoco]"' in error, out
    assert lazy == "False True", "import mbrl_agents must not import the agents"
    assert agent == "mbrl_agents.agents.pets False"


def test_the_blocker_of_the_test_above_does_block_mujoco() -> None:
    out = run_python(BLOCK_MUJOCO + textwrap.dedent("""
        try:
            import mujoco  # noqa: F401
        except ImportError:
            print("blocked")
    """))
    assert out.strip() == "blocked"


@pytest.mark.parametrize("first", ["mbrl_agents", "gymnasium"])
def test_mbrl_envs_are_registered_in_either_import_order(first: str) -> None:
    other = "gymnasium" if first == "mbrl_agents" else "mbrl_agents"
    out = run_python(f"""
        import sys
        import {first}
        import {other}
        import gymnasium as gym
        import envs

        print("envs.pendulum_swingup" in sys.modules, "PendulumSwingUpEnv" in dir(envs))
        env = gym.make("mbrl/PendulumSwingUp-v0")
        env.reset(seed=0)
        print(sorted(i for i in gym.registry if i.startswith("mbrl/")))
        # the one-shot hook is gone and Gymnasium kept its own loader
        print(any(type(f).__name__ == "_RegisterAfterGymnasium" for f in sys.meta_path))
        print(type(gym.__spec__.loader).__name__, type(gym.__loader__).__name__)
        print("envs.pendulum_swingup" in sys.modules, "envs.ball_paddle" in sys.modules)
        print(envs.PendulumSwingUpEnv is type(env.unwrapped))
    """)
    before, ids, hook, loaders, loaded, lazy_attr = out.strip().splitlines()
    assert before == "False True", "registering must import no env module; the classes are lazy attributes"
    assert ids == str(["mbrl/BallPaddle-v0", "mbrl/CartPoleSwingUp-v0", "mbrl/LinearQuadratic-v0",
                       "mbrl/PendulumSwingUp-v0"])
    assert hook == "False"
    assert "PostExec" not in loaders
    assert loaded == "True False", "gym.make imports the module of its own env only"
    assert lazy_attr == "True"


# ------------------------------------------------------------------------------ import cycles
def _package_modules(package: str) -> list[str]:
    folder = ROOT.joinpath(*package.split("."))
    return sorted(f"{package}.{p.stem}" for p in folder.glob("*.py") if p.stem != "__init__")


LAYERS = _package_modules("mbrl_agents.control") + _package_modules("mbrl_agents.models")


def _runtime_imports(module: str) -> set[str]:
    """The mbrl_agents modules that ``module`` imports when it runs: module level or inside functions,
    without ``if TYPE_CHECKING:`` blocks (annotations only, never executed)."""
    path = ROOT.joinpath(*module.split(".")).with_suffix(".py")
    tree = ast.parse(path.read_text(), filename=str(path))
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in found if m in LAYERS}


def test_no_import_cycles_among_control_and_models() -> None:
    graph = {m: _runtime_imports(m) for m in LAYERS}
    assert graph["mbrl_agents.models.gp"], "the graph should see gp's import of moment_matching"
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    cycles: list[list[str]] = []

    def dfs(m: str, stack: list[str]) -> None:
        state[m] = 1
        for dep in sorted(graph[m]):
            if state.get(dep) == 1:
                cycles.append([*stack[stack.index(dep):], dep])
            elif dep not in state:
                dfs(dep, [*stack, dep])
        state[m] = 2

    for m in LAYERS:
        if m not in state:
            dfs(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_control_and_models_import_no_layer_above_them() -> None:
    above = ("mbrl_agents.agents", "mbrl_agents.algos", "mbrl_agents.training")
    for m in LAYERS:
        path = ROOT.joinpath(*m.split(".")).with_suffix(".py")
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad = [n for n in names if n.startswith(above)]
            assert not bad, f"{m} imports {bad}"
        if m.startswith("mbrl_agents.control"):
            assert not any(d.startswith("mbrl_agents.models") for d in _runtime_imports(m)), m


def test_each_control_and_models_module_imports_alone() -> None:
    # one interpreter per module would take ~3 s each (torch); a fresh interpreter that drops
    # our modules from sys.modules between imports starts each one cold all the same
    out = run_python(f"""
        import importlib, sys
        import torch  # noqa: F401  (kept loaded: it is not ours)
        for name in {LAYERS!r}:
            for m in [m for m in sys.modules if m == "mbrl_agents" or m.startswith("mbrl_agents.")]:
                del sys.modules[m]
            importlib.import_module(name)
        print("ok")
    """)
    assert out.strip() == "ok"
