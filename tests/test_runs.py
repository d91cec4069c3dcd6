"""Runs as data: sweeps build tasks from the parsed document, never by editing the file's text."""

import pytest

from avi_orch.runs import sweep_tasks
from avi_orch.task import TaskError, parse_task

RANDOM_REGIONS = 'name = "r"\n[regions]\nkind = "random"\nn = 4\nseed = 0\n'


def test_a_sweep_sets_the_task_seed_and_never_a_nested_one():
    base = parse_task(RANDOM_REGIONS)  # no top-level seed; [regions] has its own
    runs = sweep_tasks(base, [3, 4], ["learner.iterations=7"], "f.toml")
    assert [name for name, _ in runs] == ["r-iterations7-seed3", "r-iterations7-seed4"]
    assert [t.seed for _, t in runs] == [3, 4] and all(t.learner.iterations == 7 for _, t in runs)
    assert runs[0][1].regions.to_list() == base.regions.to_list()  # the region layout kept its own seed
    written = parse_task('name = "r"\nseed = 3\n' + RANDOM_REGIONS.split("\n", 1)[1] + "[learner]\niterations = 7\n")
    assert runs[0][1].content_hash() == written.content_hash()  # the same task as writing it in the file
    assert parse_task(runs[0][1].source_text).content_hash() == written.content_hash()  # what resume reads


def test_a_sweep_accepts_any_spelling_of_the_file_and_checks_every_value():
    base = parse_task('name = "r"\nseed=0\n[learner]\niterations=5\n')  # no spaces: was a duplicate key
    (name, task), = sweep_tasks(base, [2], ["learner.hidden=[8, 8]"], "f.toml")
    assert task.learner.hidden == (8, 8) and task.seed == 2 and name == "r-hidden88-seed2"
    with pytest.raises(TaskError, match=r"^learner\.noise: must be a finite number"):
        sweep_tasks(base, [0], ["learner.noise=nan"], "f.toml")
