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
