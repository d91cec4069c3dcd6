"""A-AVI's estimate of one option's ADP row (facts §4.3), with separate or shared rollouts for R and P."""

import numpy as np
from click.testing import CliRunner

from avi_orch import open_store
from avi_orch.cli import main
from avi_orch.families.base import OptionRollouts
from avi_orch.families.rooms import RoomsProblem
from avi_orch.planning import ADP
from avi_orch.stages.estimate import record_estimate
from avi_orch.task import parse_task

from ..conftest import JOBS


def rollouts(final_region: list[int], steps: list[int]) -> OptionRollouts:
    n = len(final_region)
    return OptionRollouts(np.zeros((n, 2)), np.array(steps), np.array(final_region), np.zeros(n, bool),
                          np.zeros(n), np.empty((0, 2)))


def test_r_and_p_from_separate_or_shared_rollouts():
    problem = RoomsProblem(parse_task('name = "t"\n').problem())
    goal, other = problem.regions.goal, 0
    g = problem.gamma
    # first two rollouts reach the goal in 3 and 5 steps, the last two end in region 0 in 2 steps
    ro = rollouts([goal, goal, other, other], [3, 5, 2, 2])
    separate, shared = ADP.empty(problem.edges), ADP.empty(problem.edges)
    record_estimate(separate, 0, ro, 2, problem)
    record_estimate(shared, 0, ro, 2, problem, shared=True)
    assert separate.R[0] == shared.R[0] == (g**2 + g**4) / 2  # R from the first n, both ways
    assert separate.P[0, other] == g**2 and separate.P[0, goal] == 0  # P from the next n
    assert shared.P[0, goal] == (g**3 + g**5) / 2 and shared.P[0, other] == 0  # P from the same n


def test_shared_rollouts_halve_the_estimation_samples(tmp_path):
    text = (JOBS / "four_rooms_tiny.toml").read_text().replace("rounds = 3", "rounds = 1", 1)
    assert "rounds = 1" in text
    rows = {}
    for shared in (False, True):
        task = tmp_path / f"shared_{shared}.toml"
        task.write_text(text.replace("[avi]\n", f"[avi]\nshared_estimate_rollouts = {str(shared).lower()}\n", 1))
        res = CliRunner().invoke(main, ["run", str(task), "--store", str(tmp_path / "store"), "--workers", "0",
                                        "--name", f"shared-{shared}"])
        assert res.exit_code == 0, res.output
        store = open_store(tmp_path / "store")
        jobs = store.table("jobs", run=f"shared-{shared}")
        rows[shared] = jobs[jobs.kind == "estimate"].iloc[0]
        trained = store.table("jobs", run=f"shared-{shared}")
        rows[f"train-{shared}"] = trained[trained.kind == "train"].sort_values("key").key.tolist()
    # the same options (the second run finds them in the store and trains nothing): only the estimate differs
    assert len(rows["train-False"]) > 0 and rows["train-True"] == []
    assert rows[True].key != rows[False].key
    assert 0.3 < rows[True].samples / rows[False].samples < 0.7
