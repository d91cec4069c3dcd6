"""Keys follow the code: a stage's code changes its jobs' keys (they run again), other code does not;
a job's random stream follows its identity, so a change that keeps the numerics keeps the numbers."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from avi_orch.keys import fingerprint, identity, module_closure, store_key

from .conftest import ROOT

PRINT_FINGERPRINTS = (
    "import json; from avi_orch.stages import STAGES; "
    "print(json.dumps({f'{s}/{f}/{ln}': STAGES[s].fingerprint(f, ln) for s in STAGES "
    "for f, ln in (('rooms', 'ars'), ('rooms', 'td3'), ('ant', 'td3'), ('ant', 'ars'))}))"
)


@pytest.fixture
def package_copy(tmp_path):
    """A copy of the package to edit; ``python`` runs code against it (workers inherit PYTHONPATH)."""
    shutil.copytree(ROOT / "avi_orch", tmp_path / "avi_orch", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}

    def python(*args: str, **kw) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, timeout=300,
                              cwd=tmp_path, **kw)  # not the checkout's folder, whose avi_orch would come first

    def fingerprints() -> dict[str, str]:
        out = python("-c", PRINT_FINGERPRINTS)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)

    def edit(module: str, text: str) -> None:
        path = tmp_path / "avi_orch" / module
        path.write_text(path.read_text() + text)

    return tmp_path, python, fingerprints, edit


def changed(before: dict[str, str], after: dict[str, str]) -> set[str]:
    return {k for k in before if before[k] != after[k]}


def test_the_copy_is_what_runs(package_copy):
    root, python, *_ = package_copy
    out = python("-c", "import avi_orch; print(avi_orch.__file__)")
    assert out.stdout.strip() == str(root / "avi_orch" / "__init__.py")


def test_keys_follow_the_code_of_the_stage_family_and_learner(package_copy):
    _, _, fingerprints, edit = package_copy
    base = fingerprints()
    edit("stages/evaluate.py", "\n_SEEN = 1\n")  # a code change in one stage
    after = fingerprints()
    assert changed(base, after) == {k for k in base if k.startswith("evaluate/")}
    edit("learners/ars.py", "\n_SEEN = 2\n")  # the ARS learner: every stage that runs ARS options
    ars = fingerprints()
    assert changed(after, ars) == {k for k in base if k.endswith("/ars") and not k.startswith("plan/")}
    edit("families/ant.py", "\n_SEEN = 3\n")  # the ant family: every ant job, no rooms job
    ant = fingerprints()
    assert changed(ars, ant) == {k for k in base if "/ant/" in k}
    edit("regions.py", "\n_SEEN = 4\n")  # shared code that the stages import: every job
    assert changed(ant, fingerprints()) == set(base)


def test_keys_ignore_comments_and_code_the_jobs_do_not_use(package_copy):
    root, _, fingerprints, edit = package_copy
    base = fingerprints()
    edit("stages/train.py", "\n# a comment, and blank lines\n\n\n")
    for module in ("cli/running.py", "figures.py", "reports.py", "runs.py", "graph.py", "progress.py",
                   "families/rooms_map.py", "tables.py"):
        edit(module, "\n_NOT_A_JOB_DEPENDENCY = 1\n")
    (root / "docs").mkdir()
    (root / "docs" / "ANY.md").write_text("docs do not count")
    assert fingerprints() == base


def test_keys_ignore_docstrings_but_not_strings(package_copy):
    root, _, fingerprints, edit = package_copy
    base = fingerprints()
    path = root / "avi_orch" / "learners" / "ars.py"
    text = path.read_text()
    first = text.index('"""', text.index('"""') + 3) + 3  # the module docstring's end
    path.write_text(text[:first - 3] + " Reworded for the reader." + text[first - 3:])
    assert fingerprints() == base  # the module's docstring is not code
    edit("learners/ars.py", '\n\ndef _helper() -> None:\n    """A docstring of a new function."""\n')
    with_function = fingerprints()
    assert changed(base, with_function)  # a new function is code
    text = path.read_text()
    path.write_text(text.replace('"""A docstring of a new function."""', '"""Said differently."""'))
    assert fingerprints() == with_function  # only its docstring changed
    edit("learners/ars.py", '\n_LABEL = "a string value"\n')
    assert changed(with_function, fingerprints())  # a string that is a value counts


def test_a_declared_code_version_stands_for_the_code(package_copy):
    _, _, fingerprints, edit = package_copy
    base = fingerprints()
    edit("stages/evaluate.py", '\ncode_version = "1"\n')
    declared = fingerprints()
    evaluate = {k for k in base if k.startswith("evaluate/")}
    assert changed(base, declared) == evaluate  # declaring one is a change
    edit("stages/evaluate.py", "\n_REFACTORED = True\n")
    assert fingerprints() == declared  # code edits under a declared version change no key
    edit("stages/evaluate.py", '\ncode_version = "2"\n')  # the last assignment is not the one read
    assert fingerprints() == declared
    root = package_copy[0]
    path = root / "avi_orch" / "stages" / "evaluate.py"
    path.write_text(path.read_text().replace('code_version = "1"', 'code_version = "1.1"'))
    assert changed(declared, fingerprints()) == evaluate  # bumping it recomputes


def test_a_finished_run_reruns_only_the_stage_whose_code_changed_with_the_same_numbers(package_copy, tiny_finished):
    root, python, _, edit = package_copy
    finished, tiny = tiny_finished  # made by this checkout's code, which the copy's equals until edited
    task, store = root / "tiny.toml", root / "store"
    shutil.copy(tiny, task)
    shutil.copytree(finished, store)
    cli = ["-m", "avi_orch.cli"]
    from avi_orch import open_store

    before = open_store(store).table("evaluations", run="r")
    assert "made by other code" not in python(*cli, "status", "r", "--store", str(store)).stdout
    edit("stages/evaluate.py", "\n_EVALUATE_REVISION = 2  # same numerics, new code\n")
    status = python(*cli, "status", "r", "--store", str(store)).stdout
    assert "code: 2 finished jobs were made by other code" in status  # the two evaluations
    again = python(*cli, "run", str(task), "--store", str(store), "--name", "r", "--workers", "2")
    assert again.returncode == 0, again.stderr
    jobs = open_store(store).table("jobs", run="r")
    reran = jobs.groupby("kind").size()
    assert reran["evaluate"] == 4 and reran["train"] == 2 * 3 and reran["plan"] == 2  # only evaluate ran again
    after = open_store(store).table("evaluations", run="r")
    cols = ["iteration", "samples", "success_rate", "discounted_return", "plan"]
    pd.testing.assert_frame_equal(before[cols], after[cols])  # the stream follows the identity, not the code
    assert set(before.run) == {"r"}
    assert "made by other code" not in python(*cli, "status", "r", "--store", str(store)).stdout


def test_identity_and_key_are_pure_functions():
    a = identity("train", {"a": 1, "b": [1, 2]}, {"policy": None})
    assert a == identity("train", {"b": [1, 2], "a": 1}, {"policy": None})
    assert a != identity("train", {"a": 1, "b": [1, 2]}, {"policy": "x"})
    assert store_key(a, "f1") != store_key(a, "f2") and store_key(a, "f1") == store_key(a, "f1")


def test_module_closure_follows_imports_only():
    closure = module_closure("avi_orch.stages.plan")
    assert {"avi_orch.stages.plan", "avi_orch.stages.common", "avi_orch.planning", "avi_orch.ravi"} <= closure
    assert not closure & {"avi_orch.cli", "avi_orch.figures", "avi_orch.runs", "avi_orch.graph",
                          "avi_orch.families.rooms", "avi_orch.learners.ars"}  # plug-ins are found by name
    assert fingerprint("avi_orch.stages.plan") == fingerprint("avi_orch.stages.plan")
    assert Path(ROOT / "avi_orch" / "stages" / "plan.py").exists()
