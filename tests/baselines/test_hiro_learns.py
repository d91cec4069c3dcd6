"""HIRO learns: in an open room (the reference's env, sampled training goals, the task's goal at
evaluation) a few thousand steps bring the deterministic two-level policy clearly closer to the goal
than the untrained one."""

import numpy as np
import torch

from avi_orch.baselines.flat import flat_task
from avi_orch.baselines.hiro import Agent, episode, low_input, sim_step
from avi_orch.families import FAMILIES
from avi_orch.task import parse_task

# room (0, 0) of a 1×2 grid, 8×8: from (1.5, 1.5) to the goal square around (6.5, 6.5), 7.1 away
OPEN_ROOM = """
name = "hiro-open-room"
algorithm = "hiro"
[env]
kind = "rooms"
horizon = 40
[env.layout]
rows = 1
cols = 2
doors = [[[0, 0], [0, 1]]]
[regions]
kind = "explicit"
initial = "start"
goal = "goal"
[[regions.list]]
name = "start"
low = [1.0, 1.0]
high = [2.0, 2.0]
[[regions.list]]
name = "goal"
low = [6.0, 6.0]
high = [7.0, 7.0]
[edges]
kind = "explicit"
list = [["start", "goal"]]
[learner]
steps = 10000
env_variant = "hiro"
action_noise = 0.5   # the budget's: the reference's 0.1 barely moves the initial low level
"""
STEPS = 10000


def final_distances(agent: Agent, starts: np.ndarray) -> np.ndarray:
    """The deterministic policy's distance to the goal's centre after the horizon, one per start."""
    problem, c, d = agent.problem, agent.cfg.subgoal_every, len(agent.subgoal_bound)
    s = problem.sim_reset(starts, None)
    goal = np.zeros((len(s), d))
    for t in range(problem.horizon + 1):
        if t % c == 0:
            seen = np.concatenate([s, np.broadcast_to(agent.task_goal, s.shape)], axis=1)
            goal = agent.hi.policy(seen).astype(float)
        a = agent.lo.policy(low_input(s, goal, True))
        s2, _ = sim_step(problem, s, a.astype(float), reject=True)
        goal, s = s[:, :d] + goal - s2[:, :d], s2
    return np.linalg.norm(s - agent.task_goal, axis=1)


def test_hiro_gets_closer_to_the_goal_in_an_open_room() -> None:
    # the compiled engine, the faster one; it takes the torch engine's steps on the same minibatches
    # (tests/learners/test_td3_kernels.py), so the default engine learns alike
    torch.set_num_threads(1)
    task = flat_task(parse_task(OPEN_ROOM + 'engine = "compiled"\n'))
    problem = FAMILIES.get("rooms").problem(task.problem())
    agent = Agent(problem, task.learner, 0)
    rng = np.random.default_rng(0)
    starts = problem.initial_starts(problem.regions.initial, 50, np.random.default_rng(1))
    before = final_distances(agent, starts).mean()
    counter, episodes = [0], 0
    while counter[0] < STEPS:
        episode(agent, problem.initial_starts(problem.regions.initial, 1, rng)[0], rng, counter,
                episodes >= task.learner.initial_episodes)
        episodes += 1
    after = final_distances(agent, starts).mean()
    print(f"mean final distance: untrained {before:.2f}, after {counter[0]} steps {after:.2f}")
    assert before > 6.5  # the untrained policy barely moves (output layers in ±0.003)
    assert after < 0.6 * before
