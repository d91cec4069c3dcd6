"""The package's shape: no import cycles, no family branches outside the families, lean rooms workers."""

import ast
import subprocess
import sys
from pathlib import Path

import gymnasium as gym

from .conftest import ROOT

PACKAGE = ROOT / "avi_orch"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def top_level_imports(path: Path) -> set[str]:
    """The avi_orch modules a module imports when it is imported (function-level imports are lazy)."""
    found = set()
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("avi_orch"):
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("avi_orch")}
    return found


def test_no_import_cycles():
    modules = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {m: {i for i in top_level_imports(p) if i in modules and i != m} for m, p in modules.items()}
    # a package's __init__ is imported before its submodules, so a submodule importing its own package is no cycle
    graph = {m: {i for i in deps if not m.startswith(i + ".")} for m, deps in graph.items()}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            assert state.get(d) != 1, "import cycle: " + " -> ".join([*path, m, d])
            if d not in state:
                visit(d, [*path, m])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [])


def test_no_family_branches_outside_the_families():
    for path in PACKAGE.rglob("*.py"):
        if "families" in path.parts or "envs" in path.parts:
            continue
        text = path.read_text()
        for needle in ("is_ant", "task.maze", '== "ant"', "'ant'", "AntBatch", "RoomsGeometry"):
            assert needle not in text, f"{path.relative_to(ROOT)} branches on a family ({needle})"


def test_a_rooms_job_never_imports_mujoco(tmp_path):
    code = (
        "import sys; from avi_orch.task import load_task; from avi_orch.graph import AAVI; "
        "from avi_orch.runs import prepare_run; from avi_orch.scheduler import Scheduler, InlineExecutor; "
        "from avi_orch import Store; "
        f"t = load_task({str(ROOT / 'jobs' / 'four_rooms_tiny.toml')!r}); "
        "import dataclasses; t = dataclasses.replace(t, avi=dataclasses.replace(t.avi, rounds=1)); "
        f"s = Store({str(tmp_path)!r}); prepare_run(s, t, 'r'); "
        "AAVI(t, s, Scheduler(s, 'r', InlineExecutor), echo=lambda x: None).run(); "
        "print('mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_the_cli_and_the_results_tables_never_import_torch(tmp_path):
    """torch costs seconds to import; commands that only read tables (runs, results, status) and a
    rooms task's parsing must not pay it. Torch comes in with the first learner state read or written."""
    code = (
        "import sys; import avi_orch.cli; from avi_orch import open_store; from avi_orch.task import load_task; "
        f"load_task({str(ROOT / 'jobs' / 'nine_rooms.toml')!r}); "
        f"s = open_store({str(tmp_path / 'store')!r}, create=True); s.table('evaluations'); s.table('runs'); "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_import_avi_orch_registers_every_env():
    out = subprocess.run([sys.executable, "-c", "import avi_orch, gymnasium as gym; "
                          "env = gym.make('avi_orch/AntMaze-v0'); print(env.spec.max_episode_steps)"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT / "tests")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "501"
    import avi_orch  # noqa: F401

    assert {"avi_orch/Rooms-v0", "avi_orch/AntMaze-v0", "avi_orch/AntPush-v0", "avi_orch/AntFall-v0"} <= set(
        gym.registry)
