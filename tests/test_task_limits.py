"""Issue 27: careless sizes, counts and shapes in a task file are refused with one line naming the field,
before anything is written: cross-field rules of the learners, upper bounds, a size cap on task files
before TOML parses them, the memory a job would need, and regions with no extent."""

from __future__ import annotations

import time
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
import tomli_w
from click.testing import CliRunner

import avi_orch.config
from avi_orch import task as task_module
from avi_orch.cli import main
from avi_orch.config import GIB, MAX_TASK_BYTES, machine_memory
from avi_orch.families import FAMILIES
from avi_orch.regions import Region, RegionSet
from avi_orch.task import TaskError, apply_overrides, job_memory, load_task, parse_task, task_from_dict

from .conftest import JOBS

SHIPPED = sorted(JOBS.glob("*.toml"))
LIMIT = 16 * GIB  # the memory tests' machine: the same answer on every machine the tests run on
TRAIN = "a train job"


def derived(preset: str, *overrides: str) -> str:
    """A shipped task with ``key=value`` overrides, as TOML text."""
    return tomli_w.dumps(apply_overrides(tomllib.loads((JOBS / preset).read_text()), list(overrides)))


def refused(text: str) -> str:
    """The one-line message ``parse_task`` refuses ``text`` with."""
    with pytest.raises(TaskError) as info:
        parse_task(text, "t.toml")
    message = str(info.value)
    assert "\n" not in message
    return message


def check_cli(tmp_path: Path, text: str) -> str:
    """``avi-orch check`` on ``text``: exit 2 and one error line, which is returned."""
    path = tmp_path / "t.toml"
    path.write_text(text)
    result = CliRunner().invoke(main, ["check", str(path)])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and lines[0].startswith("avi-orch: error: "), result.output
    return lines[0].removeprefix("avi-orch: error: ")


@pytest.fixture
def machine(monkeypatch):
    """A machine with ``LIMIT`` bytes of memory."""
    monkeypatch.setattr(task_module, "memory_limit", lambda: LIMIT)


# ---------------------------------------------------------------- the shipped tasks stay valid, and cheap


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_task_loads_and_its_memory_estimate_is_modest(path, machine):
    task = load_task(path)
    family = FAMILIES.get(task.family)
    spaces = family.spaces(family.parse(task.document))
    for kind, needs in job_memory(task, spaces).items():
        assert sum(n.nbytes for n in needs) < 2 * GIB, (kind, needs)  # an honest estimate: the ant's are < 1.2 GiB
    assert len(path.read_bytes()) < MAX_TASK_BYTES // 50  # the cap is far above any real task


def test_the_machine_limit_is_this_machines_memory():
    assert 0 < task_module.memory_limit() <= machine_memory()
    assert machine_memory() <= avi_orch.config.os.sysconf("SC_PHYS_PAGES") * avi_orch.config.os.sysconf("SC_PAGE_SIZE")


# ---------------------------------------------------------------- 6: cross-field rules of the learners


@pytest.mark.parametrize(("preset", "overrides", "message"), [
    ("nine_rooms_td3_smoke.toml", ["learner.batch_size=1000000"],
     "learner.batch_size: must be <= learner.buffer_size (2000) (got 1000000); "),
    ("ant_maze.toml", ["learner.batch_size=300000"],
     "learner.batch_size: must be <= learner.buffer_size (200000) (got 300000); "),
    ("nine_rooms_td3_smoke.toml", ["learner.buffer_size=10"],
     "learner.batch_size: must be <= learner.buffer_size (10)"),
    ("nine_rooms_td3_smoke.toml", ["learner.batch_size=1000000000"],
     "learner.batch_size: must be > 0 and <= 1000000 (got 1000000000)"),
    ("nine_rooms_td3_smoke.toml", ["learner.train_every=500"], "learner.train_every: must be <= learner.steps (200)"),
    ("four_rooms_hiro_tiny.toml", ["learner.batch_size=5000", "learner.buffer_size=2000"],
     "learner.batch_size: must be <= learner.buffer_size (2000) (got 5000)"),
    ("four_rooms_tiny.toml", ["learner.top=40"], "learner.top: must not exceed learner.directions (30) (got 40)"),
    ("four_rooms_spectrl_tiny.toml", ["learner.top=100"], "learner.top: must not exceed learner.directions"),
    ("four_rooms_spectrl_tiny.toml", ["learner.min_step_size=9.0"], "learner.min_step_size: must not exceed "
                                                                    "learner.step_size"),
    ("four_rooms_tiny.toml", [f"learner.hidden={[4] * 17}"], "learner.hidden: at most 16 layers (got 17)"),
])
def test_learner_settings_that_contradict_each_other_are_refused(tmp_path, preset, overrides, message):
    assert check_cli(tmp_path, derived(preset, *overrides)).startswith(message)


# ---------------------------------------------------------------- 10, 11, 13a: upper bounds with the limit


@pytest.mark.parametrize(("preset", "override", "message"), [
    ("four_rooms_tiny.toml", "avi.vi_sweeps=1000000000000", "avi.vi_sweeps: must be > 0 and <= 100000 (got "),
    ("four_rooms_tiny.toml", "ravi.vi_sweeps=1000000000000", "ravi.vi_sweeps: must be > 0 and <= 100000"),
    ("four_rooms_tiny.toml", "avi.rounds=1000000000", "avi.rounds: must be > 0 and <= 10000 (got 1000000000)"),
    ("four_rooms_tiny.toml", "learner.iterations=1000000000000", "learner.iterations: must be > 0 and <= 1000000"),
    ("four_rooms_tiny.toml", "learner.directions=1000000000000", "learner.directions: must be > 0 and <= 100000"),
    ("four_rooms_tiny.toml", "evaluation.episodes=1000000000000", "evaluation.episodes: must be > 0 and <= 1000000"),
    ("four_rooms_tiny.toml", "avi.collect_rollouts=1000000000000", "avi.collect_rollouts: must be > 0 and <= 1000000"),
    ("four_rooms_tiny.toml", "avi.estimate_rollouts=1000000000000", "avi.estimate_rollouts: must be > 0 and <= "),
    ("four_rooms_tiny.toml", "learner.hidden=[100000, 100000]", "learner.hidden[0]: must be > 0 and <= 10000"),
    ("nine_rooms_td3_smoke.toml", "learner.buffer_size=10000000000",
     "learner.buffer_size: must be > 0 and <= 100000000"),
    ("nine_rooms_td3_smoke.toml", "learner.steps=1000000000000", "learner.steps: must be > 0 and <= 100000000"),
    ("nine_rooms_td3_smoke.toml", "learner.hidden=[100000, 100000]", "learner.hidden[0]: must be > 0 and <= 10000"),
    ("four_rooms_hiro_tiny.toml", "learner.subgoal_every=1000000", "learner.subgoal_every: must be > 0 and <= 1000"),
    ("four_rooms_spectrl_tiny.toml", "learner.iterations=1000000000000", "learner.iterations: must be > 0 and <= "),
])
def test_absurd_counts_are_refused_with_the_limit(tmp_path, preset, override, message):
    assert check_cli(tmp_path, derived(preset, override)).startswith(message)


def test_a_count_below_its_range_still_says_positive():
    assert refused(derived("four_rooms_tiny.toml", "avi.rounds=0")).startswith("avi.rounds: must be positive (got 0)")


def test_pipelined_rounds_at_the_limit_are_accepted():
    task = parse_task(derived("four_rooms_tiny.toml", "avi.rounds=10000", "avi.pipelined=true"))
    assert task.avi.rounds == 10_000


# ---------------------------------------------------------------- 13b: train_chunks and the budget they split


@pytest.mark.parametrize(("preset", "overrides", "message"), [
    ("four_rooms_tiny.toml", ["learner.iterations=2", "avi.train_chunks=1000"],
     "avi.train_chunks: must be <= learner.iterations (2) (got 1000); "),
    ("nine_rooms_td3_smoke.toml", ["avi.train_chunks=500"],
     "avi.train_chunks: must be <= learner.steps (200) (got 500)"),
    ("nine_rooms_td3_smoke.toml", ["avi.train_chunks=50", "learner.train_every=5"],
     "avi.train_chunks: must be <= learner.steps / learner.train_every (40) (got 50)"),
])
def test_more_chunks_than_budget_is_refused(tmp_path, preset, overrides, message):
    assert check_cli(tmp_path, derived(preset, *overrides)).startswith(message)


def test_chunks_up_to_the_budget_are_accepted_and_whole_task_baselines_ignore_them():
    task = parse_task(derived("four_rooms_tiny.toml", "learner.iterations=3", "avi.train_chunks=3"))
    assert task.avi.train_chunks == 3
    assert parse_task(derived("four_rooms_hiro_tiny.toml", "avi.train_chunks=1000")).avi.train_chunks == 1000


# ---------------------------------------------------------------- 13c: the memory one job would need


@pytest.mark.parametrize(("preset", "overrides", "field", "kind"), [
    ("four_rooms_tiny.toml", ["learner.hidden=[10000, 10000]"], "learner.hidden", TRAIN),
    ("four_rooms_tiny.toml", ["learner.hidden=[1000, 1000, 1000, 1000]", "learner.directions=10000"],
     "learner.hidden", TRAIN),
    ("four_rooms_tiny.toml", ["learner.iterations=1000000", "learner.directions=100000"], "learner.iterations",
     TRAIN),
    ("ant_maze.toml", ["learner.buffer_size=100000000"], "learner.buffer_size", TRAIN),
    ("nine_rooms_td3_smoke.toml", ["learner.hidden=[10000, 10000]", "learner.batch_size=1000000",
                                   "learner.buffer_size=1000000"], "learner.batch_size", TRAIN),
    ("ant_maze_hiro.toml", ["learner.buffer_size=20000000"], "learner.buffer_size", TRAIN),
    ("ant_maze_hiro.toml", ["learner.batch_size=1000", "learner.candidates=1000", "learner.subgoal_every=1000"],
     "learner.candidates", TRAIN),
    ("ant_maze_spectrl.toml", ["learner.hidden=[3000, 3000]", "learner.directions=1000"], "learner.hidden", TRAIN),
    ("four_rooms_tiny.toml", ["avi.collect_rollouts=1000000", "avi.rounds=10000"], "avi.collect_rollouts", TRAIN),
    ("nine_rooms_random.toml", ["avi.rounds=10000", "avi.pipelined=true", "avi.train_chunks=200"], "avi.rounds",
     "the run's coordinator"),
    ("nine_rooms_random.toml", ["avi.rounds=10000", "avi.train_chunks=200"], "avi.rounds",
     "the run's coordinator"),  # the barrier rounds are one job graph too
    ("four_rooms_tiny.toml", ["avi.rounds=10000", "avi.pipelined=true", "avi.train_chunks=60"], None, None),
])
def test_a_task_whose_job_would_not_fit_in_memory_is_refused(tmp_path, machine, preset, overrides, field, kind):
    text = derived(preset, *overrides)
    if field is None:  # within the limit: accepted
        assert parse_task(text)
        return
    message = check_cli(tmp_path, text)
    assert message.startswith(f"{field}: {kind} would allocate about "), message
    assert "more than this machine's 16.0 GiB of memory (got " in message


def test_the_memory_estimate_follows_the_replay_buffer_as_td3_allocates_it():
    """TD3's buffer: obs, next_obs (obs_dim each), act, rew, done in float32, and the copy ``replay()`` makes."""
    task = parse_task(derived("ant_maze.toml", "learner.buffer_size=1000000"))
    family = FAMILIES.get(task.family)
    spaces = family.spaces(family.parse(task.document))
    replay = [n for n in job_memory(task, spaces)[TRAIN] if n.field == "learner.buffer_size"]
    assert [n.nbytes for n in replay] == [2 * 1_000_000 * (2 * 30 + 8 + 2) * 4]
    from avi_orch.learners.td3 import ReplayBuffer

    buffer = ReplayBuffer(spaces.obs, spaces.act, 1000)
    assert sum(a.nbytes for a in (buffer.obs, buffer.act, buffer.rew, buffer.next_obs, buffer.done)) * 2 == \
        replay[0].nbytes / 1000


def test_flat_tasks_estimate_their_option_over_the_whole_horizon():
    task = parse_task(derived("nine_rooms_flat.toml"))
    family = FAMILIES.get(task.family)
    spaces = family.spaces(family.parse(task.document))
    full = job_memory(task, replace(spaces, option_horizon=task.horizon))
    assert sum(n.nbytes for n in full[TRAIN]) > sum(n.nbytes for n in job_memory(task, spaces)[TRAIN])


# ---------------------------------------------------------------- 12: the size of a task file, before parsing


def test_a_huge_task_file_is_refused_unparsed(tmp_path, monkeypatch):
    path = tmp_path / "big.toml"
    path.write_text('name = "t"\n' + "# padding\n" * 40_000)
    monkeypatch.setattr(tomllib, "loads", lambda *a: pytest.fail("parsed"))
    result = CliRunner().invoke(main, ["run", str(path), "--store", str(tmp_path / "s")])
    assert result.exit_code == 2
    assert result.output.strip() == (f"avi-orch: error: {path}: the task is 400,011 bytes; a task file may have at "
                                     "most 262,144 bytes (256 KiB), shorten it")
    assert not (tmp_path / "s").exists()


def test_a_long_dotted_key_is_refused_quickly(tmp_path):
    """The issue's file: 80 KB, one key of 40,000 parts; tomllib took 28 s and 6.4 GB over it."""
    path = tmp_path / "deep.toml"
    path.write_text('name = "t"\n' + ".".join(["a"] * 40_000) + " = 1\n")
    start = time.perf_counter()
    with pytest.raises(TaskError, match=rf"^{path}: line 2: a dotted key of more than 64 parts"):
        load_task(path)
    assert time.perf_counter() - start < 2
    with pytest.raises(TaskError, match=r"^t.toml: line 3: a dotted key of more than 64 parts"):
        parse_task('name = "t"\n\n[' + ".".join(['"a"'] * 100) + "]\n", "t.toml")


def test_the_caps_hold_for_stored_tasks_overrides_and_documents(monkeypatch):
    text = 'name = "t"\n' + "#" * MAX_TASK_BYTES
    with pytest.raises(TaskError, match=r"^r/task.toml: the task is 262,155 bytes; a task file may have at most"):
        parse_task(text, "r/task.toml")  # a run's stored task is parsed by parse_task
    document = tomllib.loads((JOBS / "nine_rooms.toml").read_text())
    with pytest.raises(TaskError, match=r"^--set 'learner.spec=.*: the task is"):
        apply_overrides(document, ["learner.spec=" + "x" * MAX_TASK_BYTES])
    with pytest.raises(TaskError, match=r"^--set .*a dotted key of more than 64 parts"):
        apply_overrides(document, ["learner.x={" + ".".join(["a"] * 100) + " = 1}"])
    monkeypatch.setattr(avi_orch.config, "MAX_TASK_BYTES", 500)  # a sweep's document is stored as its dump
    with pytest.raises(TaskError, match=r"^sweep \(seed 1\): the task is \d+ bytes; a task file may have at most 500"):
        task_from_dict(document | {"seed": 1}, "sweep (seed 1)")


def test_a_task_file_at_the_cap_parses():
    text = derived("four_rooms_tiny.toml")
    text += "#" * (MAX_TASK_BYTES - len(text.encode()) - 1) + "\n"
    assert len(text.encode()) == MAX_TASK_BYTES and parse_task(text).name == "four-rooms-tiny"


# ---------------------------------------------------------------- 21: regions with no extent


EXPLICIT = """name = "t"
[env]
layout = "four-rooms"
[regions]
kind = "explicit"
initial = "start"
goal = "goal"
[[regions.list]]
name = "start"
low = [3, 8]
high = [5, 10]
[[regions.list]]
name = "goal"
low = {low}
high = {high}
[edges]
kind = "explicit"
list = [["start", "goal"]]
"""


@pytest.mark.parametrize(("low", "high"), [([14, 9], [14, 9]), ([13, 9], [15, 9]), ([14, 8], [14, 10]),
                                           ([15, 10], [13, 8])])
def test_a_goal_region_with_no_extent_is_refused(tmp_path, low, high):
    message = check_cli(tmp_path, EXPLICIT.format(low=low, high=high))
    assert message.startswith("regions.list[1] (goal): high must be > low on every dimension (got low "), message


def test_a_goal_region_with_extent_is_accepted():
    assert parse_task(EXPLICIT.format(low=[13, 8], high=[15, 10])).regions.names == ["start", "goal"]


def test_random_squares_too_small_for_the_coordinates_are_refused(tmp_path):
    message = check_cli(tmp_path, 'name = "t"\n[regions]\nkind = "random"\nn = 3\nsize = 1e-20\n')
    assert message == "regions.size: a square of side 1e-20 has no extent at the layout's coordinates (random1); " \
                      "use a larger size"


def test_every_family_region_set_is_checked_for_extent(monkeypatch):
    """Any family's regions (a plug-in's too) pass through the task's check, the goal included."""
    regions = RegionSet([Region("a", (0.0, 0.0), (1.0, 1.0)), Region("g", (2.0, 2.0), (2.0, 3.0))])
    assert regions.first_flat() == (1, 0)
    assert RegionSet([Region("a", (0.0, 0.0), (1.0, 1.0))]).first_flat() is None
    rooms = FAMILIES.get("rooms")
    real = rooms.parse

    def flat_goal(raw):
        section = real(raw)
        kept = section.regions
        goal = kept.regions[kept.goal]
        squashed = replace(goal, high=(goal.low[0], goal.high[1]))
        rs = RegionSet([*kept.regions[:kept.goal], squashed, *kept.regions[kept.goal + 1:]], initial=kept.initial,
                       goal=kept.goal, centre_side=kept.centre_side)
        return replace(section, regions=rs)

    monkeypatch.setattr(rooms, "parse", flat_goal)
    assert refused(derived("four_rooms_tiny.toml")).startswith(
        "regions: door(1,0)-(1,1) has no extent on dimension 0 (low ")


def test_an_endless_stream_is_refused_after_reading_just_past_the_cap():
    with pytest.raises(TaskError, match=r"^/dev/zero: the task is more than 262,144 bytes; a task file may have"):
        load_task("/dev/zero")
