"""The clock an option observes in the final task (``evaluation.clock``, FIDELITY Q23): with
``"option"`` each option sees the steps since its region took over, as in its training; with
``"episode"`` the steps since the episode began (the reference). The rollouts of the evaluation stage
and the Python API's hierarchical policy in an env's loop give an option the same clock."""

import numpy as np
import pandas as pd
import pytest

from avi_orch.api import HierarchicalPolicy
from avi_orch.families import FAMILIES
from avi_orch.families.ant import AntProblem
from avi_orch.families.rooms import RoomsProblem
from avi_orch.task import parse_task
from tests.conftest import JOBS

CLOCK = 0.001


class ClockedRooms(RoomsProblem):
    """The rooms with the ant's clock appended to the observation: (x, y, 0.001·t)."""

    obs_dim = 3

    def sim_observe(self, state, t):
        return np.column_stack([state, np.broadcast_to(CLOCK * np.asarray(t, dtype=float), (len(state),))])

    def reclock(self, obs, t):
        out = np.array(obs, dtype=float)
        out[:, -1] = CLOCK * np.asarray(t)
        return out


def recording_actors(problem, seen):
    """Each option records the clocks it is shown and walks to its target's centre through the room
    between, half a unit a step: along y first from the upper door, along x first from the lower."""

    def actor_for(k, source, target):
        y_first = source == 0

        def actor(obs, rows=None):
            seen[k].extend(np.rint(obs[:, 2] / CLOCK).astype(int).tolist())
            d = problem.regions.centres[target] - obs[:, :2]
            along_y = np.where(y_first, np.abs(d[:, 1]) > 0.25, np.abs(d[:, 0]) <= 0.25)
            heading = np.where(along_y, np.where(d[:, 1] > 0, np.pi / 2, -np.pi / 2), np.where(d[:, 0] > 0, 0, np.pi))
            return np.column_stack([np.full(len(obs), 0.5), heading])
        return actor

    return [actor_for(k, q, t) for k, (q, _, t) in enumerate(problem.options)]


@pytest.fixture
def rooms():
    task = parse_task((JOBS / "four_rooms_tiny.toml").read_text())
    problem = ClockedRooms(task.problem())
    # the plan door(0,0)-(0,1) -> door(0,0)-(1,0) -> door(1,0)-(1,1): options 0 and 2
    assert [(q, t) for q, _, t in problem.options] == [(0, 1), (1, 0), (1, 2)]
    return task, problem, pd.DataFrame({"option": [0, 1, -1]})


def one_episode(problem, start, option_clock):
    seen = [[], [], []]
    ro = problem.task_rollouts(recording_actors(problem, seen), np.array([0, 2, -1]), start[None],
                               np.random.default_rng(0), option_clock=option_clock)
    return ro, seen


def test_the_second_option_sees_its_own_clock_or_the_episodes(rooms):
    _, problem, _ = rooms
    starts = problem.initial_starts(problem.regions.initial, 8, np.random.default_rng(3))
    for start in starts:
        own, own_seen = one_episode(problem, start, True)
        ep, ep_seen = one_episode(problem, start, False)
        assert own.reached[0] and ep.reached[0]  # both options ran: the clocks below are of both
        assert (own.steps == ep.steps).all()  # the actors ignore the clock: the same episode
        handover = len(ep_seen[0])  # the step the second option took over
        assert handover > 0 and own_seen[0] == ep_seen[0] == list(range(handover))
        assert ep_seen[2] == list(range(handover, handover + len(ep_seen[2])))
        assert own_seen[2] == list(range(len(ep_seen[2])))  # from 0, as in its training


@pytest.mark.parametrize("clock", ["option", "episode"])
def test_the_apis_policy_in_an_env_loop_sees_what_the_evaluation_gives(rooms, clock):
    task, problem, plan = rooms
    task = task.replace(**{"evaluation.clock": clock})
    start = problem.initial_starts(problem.regions.initial, 1, np.random.default_rng(5))[0]
    ro, expected = one_episode(problem, start, clock == "option")
    seen = [[], [], []]
    policy = HierarchicalPolicy(task, problem, recording_actors(problem, seen), plan, 1)
    state = problem.sim_reset(start[None], None)
    for t in range(int(ro.steps[0])):  # the env's observation carries the episode's clock
        state, _ = problem.sim_step(state, policy(problem.sim_observe(state, t)[0])[None])
    assert seen == expected and expected[2]
    policy.reset()
    assert (policy.current, policy.owner, policy.steps) == (-1, -1, 0)


def test_the_ants_clock_is_its_last_coordinate():
    task = parse_task((JOBS / "ant_maze_smoke.toml").read_text())
    problem = FAMILIES.get("ant").problem(task.problem())
    assert isinstance(problem, AntProblem)
    starts = problem.initial_starts(problem.regions.initial, 3, np.random.default_rng(0))
    state = problem.sim_reset(starts, np.random.default_rng(1))
    at_40 = problem.sim_observe(state, 40)
    np.testing.assert_array_equal(problem.reclock(at_40, 7), problem.sim_observe(state, 7))
    np.testing.assert_array_equal(problem.reclock(at_40, np.array([0, 1, 2])),
                                  problem.sim_observe(state, np.array([0, 1, 2])))
    assert problem.sim_observe(state, 40)[0, -1] == at_40[0, -1]  # reclock copies, it does not write through
