import re

import pytest

from avi_orch.task import TaskError, load_task, parse_task

from .conftest import JOBS


@pytest.mark.parametrize("path", sorted(JOBS.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_task_files_load(path):
    task = load_task(path)
    assert task.goal not in (q for q, out in enumerate(task.edges) if out)


def test_nine_rooms_default_is_faithful():
    task = load_task(JOBS / "nine_rooms.toml")
    assert sum(map(len, task.edges)) == 18
    assert (task.learner.iterations, task.learner.directions, task.learner.top) == (200, 30, 15)
    assert (task.learner.noise, task.learner.step_size) == (0.05, 0.3)
    assert task.avi.rounds == 30 and task.avi.collect_rollouts == 200 and task.avi.estimate_rollouts == 50
    assert task.horizon == 250 and task.gamma == 0.99 and task.evaluation.episodes == 500


BASE = """
name = "t"
[env]
layout = "nine-rooms"
"""


@pytest.mark.parametrize("extra, message", [
    ("[avi]\nrounds = 0\n", "avi.rounds: must be positive"),
    ("[learner]\nspeed = 3\n", "learner.speed: unknown key"),
    ("colour = 1\n", "colour: unknown key"),
    ("[regions]\nkind = \"doorways\"\ngoal = \"nowhere\"\n", "no region named 'nowhere'"),
    ("[edges]\nkind = \"explicit\"\nlist = [[\"door(0,0)-(0,1)\", \"door(9,9)-(9,8)\"]]\n",
     "edges.list[0]: region 'door(9,9)-(9,8)' does not exist"),
    ("[edges]\nkind = \"explicit\"\nlist = [[\"door(0,0)-(0,1)\", \"door(0,0)-(1,0)\"]]\n",
     "no path from the initial region"),
    ("[edges]\nkind = \"explicit\"\nlist = [[\"door(0,0)-(0,1)\", \"door(2,2)-(1,2)\"], "
     "[\"door(2,2)-(1,2)\", \"door(0,0)-(1,0)\"]]\n", "the goal region door(2,2)-(1,2) has an out-edge"),
    ("[regions]\nkind = \"explicit\"\n[[regions.list]]\nname = \"a\"\nlow = [0, 0]\nhigh = [4, 4]\n"
     "[[regions.list]]\nname = \"b\"\nlow = [3, 3]\nhigh = [6, 6]\n", "regions: a and b overlap"),
    ("[learner]\niterations = -5\n", "learner.iterations: must be positive"),
    ("[env.layout]\nrows = 2\n", None),
])
def test_bad_task_files_name_the_field(extra, message):
    text = BASE + extra if not extra.startswith("[env.layout]") else "name = \"t\"\n[env]\n[env.layout]\nrows = 2\n"
    with pytest.raises(TaskError) as info:
        parse_task(text)
    text = str(info.value)
    assert "\n" not in text
    if message:
        assert message in text
    else:
        assert "env.layout" in text


def test_explicit_regions_and_edges():
    text = BASE.replace('layout = "nine-rooms"', 'layout = "four-rooms"\nhorizon = 100') + """
[regions]
kind = "explicit"
initial = "start"
goal = "goal"
[[regions.list]]
name = "start"
low = [3, 8]
high = [5, 10]
[[regions.list]]
name = "mid"
low = [8, 3]
high = [10, 5]
[[regions.list]]
name = "goal"
low = [13, 8]
high = [15, 10]
[edges]
kind = "explicit"
list = [["start", "mid"], ["mid", "goal"]]
"""
    task = parse_task(text)
    assert task.edges == [[1], [2], []]
    assert task.content_hash() == parse_task(text + "\n# a comment\n").content_hash()


LAYOUT = 'name = "t"\n[env.layout]\nbase = "nine-rooms"\n'


@pytest.mark.parametrize("text, message", [
    ('name = "t"\n[env.layout]\nrows = "three"\ncols = 3\ndoors = [[[0, 0], [0, 1]]]\n',
     r"env\.layout\.rows: must be a whole number from 1 to 64 \(got 'three'\)"),
    (LAYOUT + "rows = 100000\n", r"env\.layout\.rows: must be a whole number from 1 to 64"),
    (LAYOUT + "cols = 3.0\n", r"env\.layout\.cols: must be a whole number"),
    (LAYOUT + "doors = [[[0, 0], [0, 1]], [[0, 1], [0, 2]], [0, 1]]\n",
     r"env\.layout\.doors\[2\]: each door is \[\[row, col\], \[row, col\]\]"),
    (LAYOUT + "doors = [[[0, 0], [0, 1.5]]]\n", r"env\.layout\.doors\[0\]: each door is .* of whole numbers"),
    (LAYOUT + "doors = [[[0, 0], [1, 1]]]\n", r"env\.layout\.doors\[0\]: rooms \(0, 0\) and \(1, 1\) are not adjacent"),
    (LAYOUT + "doors = [[[0, 0], [0, 1]], [[0, 1], [0, 0]]]\n", r"env\.layout\.doors\[1\]: door .* is listed twice"),
    (LAYOUT + "doors = []\n", r"env\.layout\.doors: a non-empty list of doors"),
    (LAYOUT + "obstacles = [[1, 2]]\n",
     r"env\.layout\.obstacles\[0\]: a box \[\[low0, low1\], \[high0, high1\]\] of finite numbers \(got \[1, 2\]\)"),
    (LAYOUT + "obstacles = [[[0, 0], [nan, 1]]]\n", r"env\.layout\.obstacles\[0\]: a box .* of finite numbers"),
    (LAYOUT + "obstacles = [[[5, 5], [1, 1]]]\n", r"env\.layout\.obstacles\[0\]: low must be <= high"),
    (LAYOUT + "obstacles = 3\n", r"env\.layout\.obstacles: a list of boxes"),
    (LAYOUT + "door_span = [3]\n",
     r"env\.layout\.door_span: two numbers \[lo, hi\] with 0 <= lo < hi <= room_size \(got \[3\]\)"),
    (LAYOUT + "door_span = [5, 3]\n", r"env\.layout\.door_span: two numbers \[lo, hi\] with 0 <= lo < hi"),
    (LAYOUT + "door_span = [3, inf]\n", r"env\.layout\.door_span: two numbers"),
    (LAYOUT + "final_room = [5, 5]\n", r"env\.layout\.final_room: room \(5, 5\) is outside the 3×3 grid"),
    (LAYOUT + "final_room = \"centre\"\n", r"env\.layout\.final_room: a room \[row, col\]"),
    (LAYOUT + "room_size = nan\n", r"env\.layout\.room_size: must be a finite number \(got nan\)"),
    (LAYOUT + "wall = -2\n", r"env\.layout\.wall: must be > 0"),
    (LAYOUT + "wall = 1e300\n", r"env\.layout\.wall: must be > 0 and <= 1e\+06"),
    (LAYOUT + "doorz = 1\n", r"env\.layout\.doorz: unknown key"),
    ('name = "t"\n[env.layout]\nbase = [1]\n', r"env\.layout\.base: the name of a built-in layout"),
    ('name = "t"\n[env.layout]\nbase = "ten-rooms"\n', r"env\.layout\.base: the name of a built-in layout"),
    ('name = "t"\n[env]\nlayout = 3\n', r"env\.layout: a built-in layout name or an \[env\.layout\] table"),
    ('name = "t"\n[env]\noption_horizon = 9223372036854775807\n', r"env\.option_horizon: must be > 0 and <= 100000"),
    ('name = "t"\n[env]\nhorizon = 100001\n', r"env\.horizon: must be > 0 and <= 100000"),
    ('name = "t"\n[env]\nkind = "ant"\noption_horizon = 1000000\n', r"env\.option_horizon: must be > 0 and <= 100000"),
    ('name = "t"\n[regions]\ninitial = 3\n', r"regions\.initial: a region name"),
    ('name = "t"\n[regions]\ngoal = "nowhere"\n', r"regions\.goal: no region named 'nowhere'"),
    ('name = "t"\n[regions]\nkind = ["doorways"]\n', r"regions\.kind: unknown kind"),
    ('name = "t"\n[regions]\ncentre_side = -1\n', r"regions\.centre_side: must be positive"),
    ('name = "t"\n[regions]\nkind = "random"\nsize = nan\n', r"regions\.size: must be a finite number"),
    ('name = "t"\n[regions]\nkind = "random"\nn = 5000\n', r"regions\.n: must be > 0 and <= 1000"),
    ('name = "t"\n[regions]\nkind = "random"\nsize = 9.0\n', r"regions\.size: a square of side 9 cannot lie in free"),
    ('name = "t"\n[regions]\nkind = "random"\nseed = -1\n', r"regions\.seed: must be >= 0"),
    ('name = "t"\n[regions]\nkind = "random"\n[edges]\nk = 1001\n', r"edges\.k: must be > 0 and <= 1000"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [1, 2]\n', r"regions\.list\[0\]: must be a table"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [0, "x"], high = [1, 1]}, '
     '{name = "b", low = [2, 2], high = [3, 3]}]\n', r"regions\.list\[0\]\.low\[1\]: must be a number"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [0, nan], high = [1, 1]}, '
     '{name = "b", low = [2, 2], high = [3, 3]}]\n', r"regions\.list\[0\]\.low\[1\]: must be a finite number"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [0, 0], high = [1, 1]}, '
     '{name = "a", low = [2, 2], high = [3, 3]}]\n', r"regions\.list\[1\]\.name: 'a' is used twice"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a\\nb", low = [0, 0], high = [1, 1]}, '
     '{name = "b", low = [2, 2], high = [3, 3]}]\n', r"regions\.list\[0\]\.name: a non-empty string"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [0, 0], high = [1, 1], dims = [0, 1.0]}, '
     '{name = "b", low = [2, 2], high = [3, 3]}]\n', r"regions\.list\[0\]\.dims: rooms regions are boxes"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [1, 1], high = [2, 2]}, '
     '{name = "wall", low = [8.5, 0.5], high = [9.5, 1.5]}]\n[edges]\nkind = "explicit"\nlist = [["a", "wall"]]\n',
     r"regions\.list\[1\]: region 'wall' contains no free state \(it lies in a wall, outside the layout or under "
     r"an obstacle\); move it or the obstacle"),
    ('name = "t"\n[regions]\nkind = "explicit"\nlist = [{name = "a", low = [1, 1], high = [2, 2]}, '
     '{name = "out", low = [40, 40], high = [41, 41]}]\n[edges]\nkind = "explicit"\nlist = [["a", "out"]]\n',
     r"regions\.list\[1\]: region 'out' contains no free state"),
    (LAYOUT + "obstacles = [[[0, 0], [10, 10]]]\n",
     r"regions: door\(0,0\)-\(0,1\) contains no free state .*; move the obstacle or choose other regions"),
    ('name = "t"\n[edges]\nkind = "explicit"\nlist = "a->b"\n', r"edges\.list: a list of \[\"from-region\""),
    ('name = "t"\n[edges]\nkind = "explicit"\nlist = [["door(0,0)-(0,1)"]]\n', r"edges\.list\[0\]: each edge is"),
    ('name = "t"\n[edges]\nkind = "explicit"\nlist = [[1, 2]]\n', r"edges\.list\[0\]: each edge is"),
])
def test_bad_layouts_regions_and_edges_give_one_line_naming_the_field(text, message):
    with pytest.raises(TaskError) as info:
        parse_task(text)
    assert "\n" not in str(info.value)
    assert re.match(message, str(info.value)), str(info.value)


def test_obstacle_layouts_keep_their_regions():
    """The free-state check refuses no shipped region kind next to the 9-Rooms obstacle except the one
    it covers: the centre square of the middle room lies under the box."""
    for kind in ("doorways", "full-rooms"):
        parse_task(f'name = "t"\n[env]\nlayout = "nine-rooms-obstacle"\n[regions]\nkind = "{kind}"\n')
    with pytest.raises(TaskError, match=r"^regions: centre\(1,1\) contains no free state"):
        parse_task('name = "t"\n[env]\nlayout = "nine-rooms-obstacle"\n[regions]\nkind = "room-centers"\n')
