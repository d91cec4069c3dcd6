"""The ant mazes on real MuJoCo physics: build, step, reset, blocks, chasm, regions, batched = single-env physics."""

import mujoco
import numpy as np
import pytest

from avi_orch.envs.ant import (
    MAZES,
    AntBatch,
    AntMazeEnv,
    cell_centres,
    maze_model,
    push_penalty_threshold,
    pushed_block,
    sample_start,
)
from avi_orch.families import FAMILIES
from avi_orch.task import TaskError, parse_task

from ..conftest import JOBS


@pytest.mark.parametrize("maze, dims", [("AntMaze", 30), ("AntPush", 34), ("AntFall", 34)])
def test_envs_build_reset_and_step(maze, dims):
    env = AntMazeEnv(maze)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (dims,) and env.model.opt.timestep == 0.02
    assert np.allclose(env.model.actuator_ctrlrange, [-30, 30]) and np.allclose(env.model.actuator_gear[:, 0], 1)
    assert abs(obs[0]) <= 0.1 and abs(obs[1]) <= 0.1  # torso starts at the robot cell ± 0.1
    for _ in range(20):
        obs, reward, terminated, _, _ = env.step(env.action_space.sample())
    n = env.n_block
    np.testing.assert_array_equal(obs[:15 + n], env.data.qpos[:15 + n])
    np.testing.assert_array_equal(obs[15 + n:29 + 2 * n], env.data.qvel[:14 + n])
    assert obs[-1] == pytest.approx(0.02) and reward == 0.0 and not terminated


def test_maze_geometry_follows_the_structure():
    centres = cell_centres(MAZES["AntMaze"])
    assert centres[(1, 1)] == (0.0, 0.0) and centres[(3, 1)] == (0.0, 16.0) and centres[(1, 3)] == (16.0, 0.0)
    env = AntMazeEnv("AntMaze")
    walls = [env.model.geom(i).name for i in range(env.model.ngeom) if env.model.geom(i).name.startswith("wall")]
    assert len(walls) == sum(v == 1 for row in MAZES["AntMaze"].structure for v in row)


def test_push_block_moves_when_pushed():
    env = AntMazeEnv("AntPush")
    env.reset(seed=0)
    # put the torso just south of the block (block centred at (0, 8), 8x8) and drive it north
    env.data.qpos[:3] = [0.0, 3.2, 0.75]
    env.data.qvel[:2] = [0.0, 8.0]
    mujoco.mj_forward(env.model, env.data)
    before = env.data.qpos[15:17].copy()
    for _ in range(5):
        env.step(np.zeros(8))
    assert env.data.qpos[16] - before[1] > 0.05  # the block slid north


def test_the_walls_at_its_corners_hold_the_reference_push_block():
    """Flush with the walls (the reference's block), 1 N for 2 s leaves it where it lies and 3 N moves
    it 0.5; cleared of them (0.99 of the cell) both move it, 3 N five times as far."""
    flush, clear = maze_model("AntPush"), maze_model("AntPush", 0.99)
    assert abs(pushed_block(flush, 1.0, 2.0)) < 0.03 and 0.3 < pushed_block(flush, 3.0, 2.0) < 0.7
    assert pushed_block(clear, 1.0, 2.0) > 0.4 and pushed_block(clear, 3.0, 2.0) > 4 * pushed_block(flush, 3.0, 2.0)
    with pytest.raises(ValueError, match="push_block_size"):
        maze_model("AntPush", 0.5)


def test_push_block_size_reaches_the_physics_and_the_key_only_when_set():
    text = (JOBS / "ant_push.toml").read_text()
    assert "push_block_size = 0.99 " in text  # the shipped task clears the block of the walls
    default, clear = parse_task(text.replace("push_block_size = 0.99 ", "push_block_size = 1.0 ", 1)), parse_task(text)
    family = FAMILIES.get("ant")
    assert "push_block_size" not in family.problem_spec(default)  # the reference's block: the keys of old runs
    spec = family.problem_spec(clear)
    assert spec["push_block_size"] == 0.99
    block = family.problem(spec).batch.model.geom("block_geom").size
    np.testing.assert_allclose(block[:2], [3.96, 3.96])
    assert family.gym_env(clear)[1]["push_block_size"] == 0.99
    fall = (JOBS / "ant_fall.toml").read_text().replace("[env]\n", "[env]\npush_block_size = 0.99\n", 1)
    with pytest.raises(TaskError, match=r"^env.push_block_size: sets AntPush's block only, and the maze is AntFall"):
        parse_task(fall)


def test_the_push_penalty_counts_from_the_walls_so_a_cleared_block_rattling_in_its_clearance_is_no_push():
    """The reference's 0.01 is past a flush block's walls. The 0.99 block rattles in its 0.04 of
    clearance under random actions from the gap's starts: 0.01 from its centre was crossed in a third
    of those steps (the penalty on for no push); 0.01 past the walls is not, and a real push north is."""
    assert push_penalty_threshold() == 0.01 and push_penalty_threshold(0.99) == pytest.approx(0.05)
    batch, rng = AntBatch("AntPush", 0.99), np.random.default_rng(0)
    state = batch.reset(np.stack([sample_start("AntPush", 3, rng) for _ in range(20)]), rng)
    y = []
    for t in range(30):
        state = batch.step(state, rng.uniform(-30, 30, (20, 8)))
        y.append(batch.obs(state, t + 1)[:, 16])
    y = np.array(y)
    assert (y > 0.01).mean() > 0.1 and (y > push_penalty_threshold(0.99)).mean() == 0
    family = FAMILIES.get("ant")
    problem = family.problem(family.problem_spec(parse_task((JOBS / "ant_push.toml").read_text())))
    env = problem.edge_env(3, 4, 10.0)
    obs = np.zeros(34)
    obs[:2] = [0.0, 19.0]  # at the goal's centre: the reward is the penalty alone
    obs[16] = 0.03
    assert env.reward(obs) == 0.0
    obs[16] = 0.2  # pushed north past its clearance, toward the exit it jams
    assert env.reward(obs) == -10.0


def test_fall_block_drops_into_the_chasm():
    env = AntMazeEnv("AntFall")
    env.reset(seed=0)
    assert env.data.qpos[16] == 0.0
    env.data.qpos[15] = 8.0  # slide the block north over the chasm (y-slide limit)
    mujoco.mj_forward(env.model, env.data)
    for _ in range(30):
        env.step(np.zeros(8))
    assert env.data.qpos[16] == pytest.approx(-4.0, abs=0.1)  # it fell to the chasm floor, level with the path


def test_goal_reward_is_one():
    env = AntMazeEnv("AntMaze", horizon=10)
    env.reset(seed=0)
    env.data.qpos[:2] = [0.0, 14.9]
    env.data.qvel[:2] = [0.0, 5.0]
    mujoco.mj_forward(env.model, env.data)
    rewards = [env.step(np.zeros(8))[1] for _ in range(3)]
    assert 1.0 in rewards


def test_region_map_on_known_positions():
    from avi_orch.envs.ant import ant_regions

    regions = ant_regions("AntPush")
    pts = np.array([[0.0, 0.0], [-9.5, 0.0], [-9.5, 9.5], [-2.0, 9.5], [0.0, 19.0], [5.0, 5.0]])
    assert regions.locate(pts).tolist() == [0, 1, 2, 3, 4, -1]
    maze = ant_regions("AntMaze")
    assert maze.locate(np.array([[14.0, 2.0], [14.0, 14.0], [0.0, 16.0], [8.0, 0.0]])).tolist() == [1, 2, 3, -1]


def test_start_samplers_follow_the_reference_q18():
    from avi_orch.envs.ant import ANT_REGIONS, sample_start

    rng = np.random.default_rng(0)
    for maze, region, axis, (low, high) in (("AntPush", 3, 0, (1.9, 2.1)), ("AntFall", 2, 1, (7.0, 8.0))):
        starts = np.array([sample_start(maze, region, rng) for _ in range(400)])
        r = ANT_REGIONS[maze][region]
        assert np.all(np.abs(starts[:, :2] - r.centre) <= np.array(r.half) + 1e-12)
        assert starts[:, 2].min() >= low and starts[:, 2].max() <= high and np.all(starts[:, 3] == 0)
        # the block's offset never lies behind the ant's own offset: the ant never starts inside it
        assert np.all(starts[:, 2] - r.block[0] >= starts[:, axis] - r.centre[axis])
    env = AntMazeEnv("AntPush")
    env.reset(seed=0, options={"xy": starts[0]})
    np.testing.assert_allclose(env.data.qpos[[0, 1, 15, 16]], starts[0])
    fall = AntMazeEnv("AntFall")
    obs, _ = fall.reset(seed=0, options={"xy": sample_start("AntFall", 1, rng)})
    assert obs[2] > 4.0  # the torso starts on the platforms (the reference set no height, Q18)


def test_fall_r2_starts_leave_the_ant_outside_the_block():
    from avi_orch.envs.ant import AntBatch, sample_start

    batch, rng = AntBatch("AntFall"), np.random.default_rng(0)
    state = batch.reset(np.array([sample_start("AntFall", 2, rng) for _ in range(100)]), rng)
    torso_z = state[:, 3].copy()
    for _ in range(20):
        state = batch.step(state, np.zeros((100, 8)))
    assert state[:, 17].max() < 0.05  # no start lifts the block above its rest (an ant inside it would)
    assert np.abs(state[:, 3] - torso_z).max() < 0.3  # nor throws the ant


@pytest.mark.parametrize("maze, solimp", [("AntMaze", 0.8), ("AntPush", 0.995), ("AntFall", 0.995)])
def test_contact_parameters_hold_for_every_geom(maze, solimp):
    # the reference sets them in the default class: the ant's legs and the floor have them too
    model = AntMazeEnv(maze).model
    np.testing.assert_allclose(model.geom_solimp[:, :3], np.tile([solimp, solimp, 0.01], (model.ngeom, 1)))
    np.testing.assert_allclose(model.geom_solref, np.tile([0.02, 1.0], (model.ngeom, 1)))


def test_fall_block_pushed_to_its_limit_falls_beside_the_ant():
    # an ant at r2 holds the block at its limit: with the reference's joint margin and contact
    # parameters it falls onto the chasm floor instead of hanging on the far platform by friction
    from avi_orch.envs.ant import AntBatch, sample_start

    batch, rng = AntBatch("AntFall"), np.random.default_rng(1)
    state = batch.reset(np.array([sample_start("AntFall", 2, rng) for _ in range(48)]), rng)
    for _ in range(30):
        state = batch.step(state, np.zeros((48, 8)))
    state[:, 16] = 8.0
    for _ in range(30):
        state = batch.step(state, np.zeros((48, 8)))
    np.testing.assert_allclose(state[:, 17], -4.0, atol=0.1)


def test_gym_registration_and_the_fall_structure():
    # (the top-down map drawing is avi_orch.figures' business and is tested with it)
    import gymnasium as gym

    import avi_orch.envs  # noqa: F401

    env = gym.make("avi_orch/AntFall-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (34,)
    cells = [v for row in MAZES["AntFall"].structure for v in row]
    assert (cells.count(1), cells.count(-1), cells.count("M")) == (16, 2, 1)  # facts §6.4 structure
    model = env.unwrapped.model
    names = [model.geom(i).name for i in range(model.ngeom)]
    assert sum(n.startswith("wall_") for n in names) == 16 and "block_geom" in names
    assert sum(n.startswith("platform_") for n in names) == len(cells) - 2  # no platform over the chasm


def test_fall_block_in_the_chasm_can_be_crossed():
    env = AntMazeEnv("AntFall")
    env.reset(seed=0)
    env.data.qpos[15] = 8.0  # push the block north over the chasm; it falls in
    mujoco.mj_forward(env.model, env.data)
    for _ in range(30):
        env.step(np.zeros(8))
    assert env.data.xpos[env.model.body("block").id][1] == pytest.approx(16.0, abs=0.05)  # fills the chasm cell
    # launch the ant north from the platform south of the chasm: it slides across on the block
    env.data.qpos[:3] = [8.0, 11.0, 4.75]
    env.data.qvel[:] = 0.0
    env.data.qvel[1] = 12.0
    mujoco.mj_forward(env.model, env.data)
    heights = []
    for _ in range(40):
        env.step(np.zeros(8))
        heights.append(env.data.qpos[2])
    assert env.data.qpos[1] > 19.0 and min(heights) > 4.0  # past the chasm (y 12-20), never below the platforms
    # without the block the same spot is a hole: the ant falls to the chasm floor
    hole = AntMazeEnv("AntFall")
    hole.reset(seed=0)
    hole.data.qpos[:3] = [8.0, 16.0, 4.75]
    mujoco.mj_forward(hole.model, hole.data)
    for _ in range(20):
        hole.step(np.zeros(8))
    assert hole.data.qpos[2] < 2.0


@pytest.mark.parametrize("maze", ["AntMaze", "AntPush", "AntFall"])
def test_batched_physics_matches_the_gym_env_exactly(maze):
    """Three gym envs (different seeds and actions) against one AntBatch holding all three, bit for bit."""
    from avi_orch.envs.ant import STATE, AntBatch

    envs = [AntMazeEnv(maze) for _ in range(3)]
    batch = AntBatch(maze)
    state = np.empty((len(envs), batch.nstate))
    for i, env in enumerate(envs):
        env.reset(seed=3 + i)
        mujoco.mj_getState(env.model, env.data, state[i], STATE)
    rng = np.random.default_rng(0)
    for t in range(1, 31):
        actions = rng.uniform(-30, 30, (len(envs), 8))
        obs = np.stack([env.step(a)[0] for env, a in zip(envs, actions, strict=True)])
        state = batch.step(state, actions)
        np.testing.assert_array_equal(batch.obs(state, t), obs)


def test_reset_from_a_full_observation_restores_the_ant():
    from avi_orch.envs.ant import AntBatch

    batch = AntBatch("AntPush")
    rng = np.random.default_rng(0)
    state = batch.reset(np.array([[0.0, 0.0, 0.3, 0.0]]), rng)
    for _ in range(5):
        state = batch.step(state, rng.uniform(-30, 30, (1, 8)))
    obs = batch.obs(state, 5)  # a state collected in D is an observation
    again = batch.reset(obs, rng)
    np.testing.assert_array_equal(batch.obs(again, 5), obs)  # qpos and qvel, block joints included


def test_push_penalty_bench_prints_both_thresholds_and_refuses_a_bad_size():
    import subprocess
    import sys

    from ..conftest import ROOT

    bench = [sys.executable, str(ROOT / "bench" / "push_penalty.py")]
    out = subprocess.run([*bench, "--episodes", "4", "--steps", "3"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines()[1:]]
    assert len(rows) == 12  # the flush block has one threshold, the cleared one two, per starts and actions
    on = {(r[0], r[1], r[2], r[3]): float(r[5]) for r in rows}
    assert on["0.99", "gap", "zero", "0.010"] > 0 and on["0.99", "gap", "zero", "0.050"] == 0  # the rattle
    bad = subprocess.run([*bench, "--episodes", "0"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "--episodes" in bad.stderr and "Traceback" not in bad.stderr
