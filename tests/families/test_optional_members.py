"""A plug-in family needs only A-AVI's members; one that lists a baseline without the final-task
members that baseline steps through is refused when its task is parsed, in one line."""

import pytest

from avi_orch.families import FAMILIES
from avi_orch.families.base import Problem
from avi_orch.families.rooms import RoomsFamily, RoomsProblem
from avi_orch.task import TaskError, parse_task
from tests.conftest import JOBS


class CorridorProblem(Problem):
    """Only what A-AVI calls, by delegation to the rooms' problem (no ``sim_*``, no ``goal_space``)."""

    state_dim = obs_dim = 2

    def __init__(self, spec):
        super().__init__(spec)
        self.rooms = RoomsProblem(spec)
        self.action_scale = self.rooms.action_scale

    def initial_starts(self, region, n, rng):
        return self.rooms.initial_starts(region, n, rng)

    def option_rollouts(self, *args, **kwargs):
        return self.rooms.option_rollouts(*args, **kwargs)

    def task_rollouts(self, *args, **kwargs):
        return self.rooms.task_rollouts(*args, **kwargs)

    def edge_env(self, source, target, penalty=0.0):
        return self.rooms.edge_env(source, target, penalty)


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


def test_a_family_without_the_final_task_members_runs_a_avi(corridor):
    task = parse_task(task_text("four_rooms_tiny.toml"))
    problem = FAMILIES.get("corridor").problem(task.problem())
    assert isinstance(problem, CorridorProblem)  # no abstract member left unimplemented
    with pytest.raises(NotImplementedError, match=r"CorridorProblem\.sim_step"):
        problem.sim_step(None, None)


def test_a_baseline_it_cannot_serve_is_refused_when_parsed(corridor):
    with pytest.raises(TaskError) as info:
        parse_task(task_text("four_rooms_hiro_tiny.toml"))
    message = str(info.value)
    assert message.startswith("algorithm: hiro steps the final task through Problem.sim_reset") and "\n" not in message
    assert "Problem.goal_space" in message and "the corridor family does not implement" in message
