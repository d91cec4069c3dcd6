"""A plug-in family is a batched simulator plus its regions: the episodes come from
``avi_orch.families.rollouts``. One that lists HIRO without the subgoal space HIRO needs is refused
when its task is parsed, in one line."""

import numpy as np
import pytest

from avi_orch.families import FAMILIES
from avi_orch.families.base import PositionState, Problem
from avi_orch.families.rooms import RoomsFamily, RoomsProblem
from avi_orch.task import TaskError, parse_task
from tests.conftest import JOBS


class CorridorProblem(PositionState, Problem):
    """Only the simulator, by delegation to the rooms' geometry (no rollouts, no ``goal_space``)."""

    def __init__(self, spec):
        super().__init__(spec)
        self.rooms = RoomsProblem(spec)
        self.action_scale = self.rooms.action_scale

    def initial_starts(self, region, n, rng):
        return self.rooms.initial_starts(region, n, rng)

    def sim_step(self, state, actions):
        return self.rooms.geometry.step(state, actions)


class CorridorFamily(RoomsFamily):
    name = "corridor"
    algorithms = ("a-avi", "hiro")

    def problem(self, spec):
        return CorridorProblem(spec)


@pytest.fixture
def corridor():
    FAMILIES.register("corridor", f"{__name__}:CorridorFamily")
    yield
    FAMILIES._registered.pop("corridor", None)
    FAMILIES._instances.pop("corridor", None)


def task_text(preset: str) -> str:
    return (JOBS / preset).read_text().replace('kind = "rooms"', 'kind = "corridor"')


class NoStepProblem(PositionState, Problem):
    """A simulator without its step."""

    action_scale = RoomsProblem.action_scale

    def initial_starts(self, region, n, rng):
        return self.regions.sample_centre(region, n, rng)


class NoStepFamily(CorridorFamily):
    def problem(self, spec):
        return NoStepProblem(spec)


class GatheredCorridorProblem(CorridorProblem):
    step_all_rows = False  # only the live rows are stepped (as the ant)


def test_a_family_of_only_a_simulator_gets_the_papers_episode_rules(corridor):
    task = parse_task(task_text("four_rooms_tiny.toml"))
    problem = FAMILIES.get("corridor").problem(task.problem())
    gathered = GatheredCorridorProblem(task.problem())
    rng = np.random.default_rng(0)
    source, _, target = problem.options[0]
    centre = problem.regions.centres[target]

    def actor(obs, rows=None):  # towards the target, with a wobble that sends some into a wall
        d = centre - obs
        return np.column_stack([np.ones(len(obs)), np.arctan2(d[:, 1], d[:, 0]) + 2 * np.sin(7 * obs.sum(1))])

    starts = problem.initial_starts(problem.regions.initial, 256, rng)
    ro = problem.option_rollouts(source, target, actor, starts, rng, keep_visited=True)
    last = problem.option_horizon + 1
    assert 0 < ro.crashed.sum() < len(starts)  # the actor crashes some episodes, not all
    np.testing.assert_array_equal(ro.final_region[ro.crashed], -1)  # a crash ends nowhere (Q4 fix)
    ended = ~ro.crashed & (ro.steps < last)  # the rest ended early only by leaving the source region
    assert ended.any() and not np.isin(ro.final_region[ended], [source, -1]).any()
    assert ro.steps.max() <= last and len(ro.visited) == ro.steps.sum()
    # stepping every row or only the live ones is the same episode
    other = gathered.option_rollouts(source, target, actor, starts, rng, keep_visited=True)
    for field in ("final_states", "steps", "final_region", "crashed", "closest", "visited"):
        np.testing.assert_array_equal(getattr(ro, field), getattr(other, field), err_msg=field)
    choice = np.full(len(problem.regions), -1)
    choice[source] = 0
    tr = problem.task_rollouts([actor], choice, starts, rng, record=True)
    assert tr.trajectories.shape[1:] == (len(starts), 2) and not (tr.reached & tr.crashed).any()
    with pytest.raises(NotImplementedError, match=r"CorridorProblem\.goal_space"):
        problem.goal_space(1.0)


def test_hiro_without_its_subgoal_space_is_refused_when_parsed(corridor):
    with pytest.raises(TaskError) as info:
        parse_task(task_text("four_rooms_hiro_tiny.toml"))
    message = str(info.value)
    assert message.startswith("algorithm: hiro needs Problem.goal_space") and "\n" not in message
    assert "the corridor family does not implement" in message


def test_a_family_without_its_simulator_is_refused_when_parsed():
    FAMILIES.register("nostep", f"{__name__}:NoStepFamily")
    try:
        with pytest.raises(TaskError) as info:
            parse_task(task_text("four_rooms_tiny.toml").replace('kind = "corridor"', 'kind = "nostep"'))
    finally:
        FAMILIES._registered.pop("nostep", None)
        FAMILIES._instances.pop("nostep", None)
    message = str(info.value)
    assert message.startswith("env.kind: the nostep family cannot make its Problem") and "\n" not in message
    assert "sim_step" in message
