"""Rooms geometry (facts §1.7), checked against a plain scalar transcription of the rules."""

import math

import gymnasium as gym
import numpy as np
import pytest

import avi_orch.envs  # noqa: F401 - registers avi_orch/Rooms-v0
from avi_orch.envs import RoomsEnv, RoomsGeometry, builtin_layout
from avi_orch.families.rooms_regions import doorway_regions


def scalar_legal(layout, s):
    """Facts §1.7 'Legal point', one point at a time, written independently of the vectorised code."""
    p_size, r = layout.partition, layout.room_size
    lo, hi = layout.door_span
    if s[0] < 0 or s[1] < 0:
        return False
    a, b = math.floor(s[0] / p_size), math.floor(s[1] / p_size)
    if a >= layout.rows or b >= layout.cols:
        return False
    p0, p1 = s[0] - p_size * a, s[1] - p_size * b
    doors = {frozenset(d) for d in layout.doors}
    if p0 <= r and p1 <= r:
        return True
    if p0 > r and lo <= p1 <= hi:
        return frozenset(((a, b), (a + 1, b))) in doors
    if p1 > r and lo <= p0 <= hi:
        return frozenset(((a, b), (a, b + 1))) in doors
    return False


def scalar_blocked(layout, s1, s2):
    p_size, r = layout.partition, layout.room_size
    lo, hi = layout.door_span
    for (l0, l1), (h0, h1) in layout.obstacles:
        if l0 <= s2[0] <= h0 and l1 <= s2[1] <= h1:
            return True
    if not scalar_legal(layout, s2):
        return True

    def part(s):
        a, b = math.floor(s[0] / p_size), math.floor(s[1] / p_size)
        return (a, b), (s[0] - p_size * a, s[1] - p_size * b)

    (c1, q1), (c2, q2) = part(s1), part(s2)
    room1, room2 = q1[0] <= r and q1[1] <= r, q2[0] <= r and q2[1] <= r
    if room1 == room2:
        return False
    (rs, rc), (ds, dc, dq) = ((s1, c1), (s2, c2, q2)) if room1 else ((s2, c2), (s1, c1, q1))
    ax = 0 if dq[0] > r else 1
    other = 1 - ax
    face = p_size * dc[ax] + r if rc[ax] == dc[ax] else p_size * (dc[ax] + 1)
    t = (face - rs[ax]) / (ds[ax] - rs[ax])
    cross = rs[other] + t * (ds[other] - rs[other])
    return not (lo <= cross - p_size * dc[other] <= hi)


@pytest.mark.parametrize("name", ["nine-rooms", "nine-rooms-obstacle", "sixteen-rooms"])
def test_legal_and_blocked_match_the_scalar_rules(name):
    layout = builtin_layout(name)
    geometry = RoomsGeometry(layout)
    rng = np.random.default_rng(1)
    ext = np.array(layout.extent)
    s1 = rng.uniform(-1, ext + 1, size=(20000, 2))
    s1 = s1[geometry.legal(s1)]
    # bias toward doors so that room<->door crossings are common
    doors = np.array([np.mean(layout.door_rectangle(d), axis=1) for d in layout.doors])
    near = doors[rng.integers(len(doors), size=4000)] + rng.uniform(-1.5, 1.5, size=(4000, 2))
    s1 = np.concatenate([s1, near[geometry.legal(near)]])
    angle = rng.uniform(-np.pi, np.pi, len(s1))
    step = rng.uniform(0, 1, len(s1))[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    s2 = s1 + step
    legal = geometry.legal(s2)
    blocked = geometry.blocked(s1, s2)
    for i in range(len(s1)):
        assert legal[i] == scalar_legal(layout, s2[i]), s2[i]
        assert blocked[i] == scalar_blocked(layout, s1[i], s2[i]), (s1[i], s2[i])
    assert 0.01 < blocked.mean() < 0.9  # both outcomes are exercised


def test_known_points():
    g = RoomsGeometry(builtin_layout("nine-rooms"))
    pts = np.array([[4, 4], [9, 4], [9, 2], [8.5, 8.5], [4, 9], [14, 9], [29, 4], [30, 4], [-0.1, 3], [4, 29],
                    [9, 14]])
    #                 room   door   wall   corner      door    door     wall     edge    outside  wall  closed
    assert g.legal(pts).tolist() == [True, True, False, False, True, True, False, False, False, False, False]


def test_door_crossings():
    g = RoomsGeometry(builtin_layout("nine-rooms"))
    s1 = np.array([[7.8, 3.5], [7.8, 2.9], [7.9, 2.5], [9.5, 4.0], [4.0, 9.5], [4.0, 8.5]])
    s2 = np.array([[8.7, 3.5], [8.7, 2.9], [8.3, 3.1], [10.4, 4.0], [4.0, 10.4], [4.0, 7.6]])
    # through the opening; into the wall; end point in the door but the segment clips the
    # door's corner (Q4: still a collision); door to the next room; door to the next room; door to own room
    assert g.blocked(s1, s2).tolist() == [False, True, True, False, False, False]


def test_obstacle_blocks_the_middle_room():
    g = RoomsGeometry(builtin_layout("nine-rooms-obstacle"))
    free = RoomsGeometry(builtin_layout("nine-rooms"))
    s1, s2 = np.array([[11.5, 14.0]]), np.array([[12.4, 14.0]])
    assert g.blocked(s1, s2)[0] and not free.blocked(s1, s2)[0]


def test_region_map_doorways():
    layout = builtin_layout("nine-rooms")
    regions = doorway_regions(layout)
    pts = np.array([[4, 9], [9, 4], [19, 24], [18, 24], [20.0, 23.0], [14, 14], [3, 8]])
    assert regions.locate(pts).tolist() == [0, 1, 8, 8, 8, -1, 0]


def test_gym_env_matches_batched_stepper():
    """Four gym envs step in lockstep with one batched RoomsGeometry.step call, bit for bit."""
    geometry = RoomsGeometry(builtin_layout("nine-rooms"))
    envs = [gym.make("avi_orch/Rooms-v0", layout="nine-rooms") for _ in range(4)]
    obs = np.stack([env.reset(seed=3 + i)[0] for i, env in enumerate(envs)])
    rng = np.random.default_rng(0)
    crashes = 0
    for _ in range(200):
        actions = rng.uniform([-1, -np.pi / 2], [1, np.pi / 2], size=(len(envs), 2))
        expected, blocked = geometry.step(obs, actions)
        for i, env in enumerate(envs):
            obs_i, _reward, terminated, truncated, info = env.step(actions[i])
            np.testing.assert_array_equal(obs_i, expected[i])
            assert info["crashed"] == bool(blocked[i])
            crashes += info["crashed"]
            obs[i] = env.reset()[0] if terminated or truncated else obs_i
    assert 0 < crashes < 200 * len(envs)  # both outcomes compared


def test_env_start_and_horizon():
    env = RoomsEnv("nine-rooms", horizon=5)
    obs, info = env.reset(seed=0)
    assert info["region"] == 0 and np.all(np.abs(obs - np.array([4.0, 9.0])) <= 0.5)
    steps = 0
    while True:
        _, _, terminated, truncated, _ = env.step(np.zeros(2))  # stand still: never crashes
        steps += 1
        if terminated or truncated:
            break
    assert truncated and steps == 6  # horizon + 1 moves (the reference's counter)


def test_goal_reward_is_one():
    env = RoomsEnv("four-rooms", horizon=50)
    env.reset(seed=0)
    env._state = np.array([14.0, 7.5])
    _, reward, terminated, _, _ = env.step(np.array([1.0, np.pi / 2]))
    assert terminated and reward == 1.0
