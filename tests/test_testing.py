"""The conformance kit (avi_orch.testing) on the built-ins, a plug-in family, and broken plug-ins."""

import dataclasses

import numpy as np
import pytest
from click.testing import CliRunner

from avi_orch.cli import main
from avi_orch.families import FAMILIES
from avi_orch.learners import LEARNERS
from avi_orch.learners.ars import ARS
from avi_orch.testing import ConformanceError, check_family, check_learner
from tests.families.test_optional_members import CorridorFamily, CorridorProblem

from .conftest import JOBS

TINY = JOBS / "four_rooms_tiny.toml"


class AAVICorridor(CorridorFamily):
    algorithms = ("a-avi",)


class ListStarts(CorridorProblem):
    def initial_starts(self, region, n, rng):
        return self.rooms.initial_starts(region, n, rng).tolist()


class LongEpisodes(CorridorProblem):
    def option_rollouts(self, *args, **kwargs):
        ro = self.rooms.option_rollouts(*args, **kwargs)
        return dataclasses.replace(ro, steps=ro.steps + self.option_horizon + 1)


class NowhereEpisodes(CorridorProblem):
    """A fast path that breaks the episode rules: every episode ends in no region."""

    def option_rollouts(self, *args, **kwargs):
        ro = super().option_rollouts(*args, **kwargs)
        return dataclasses.replace(ro, final_region=np.full_like(ro.final_region, -1))


class ListStartsFamily(AAVICorridor):
    def problem(self, spec):
        return ListStarts(spec)


class LongEpisodesFamily(AAVICorridor):
    def problem(self, spec):
        return LongEpisodes(spec)


class NowhereEpisodesFamily(AAVICorridor):
    def problem(self, spec):
        return NowhereEpisodes(spec)


class NumpyStateLearner(ARS):
    def train(self, job):
        out = super().train(job)
        return dataclasses.replace(out, state={**out.state, "extra": np.zeros(2)})


@pytest.fixture
def registered():
    names = []

    def register(registry, name, cls):
        registry.register(name, f"{__name__}:{cls.__name__}")
        names.append((registry, name))

    yield register
    for registry, name in names:
        registry._registered.pop(name, None)
        registry._instances.pop(name, None)


def test_the_built_ins_conform():
    assert check_family("rooms", TINY) == ["attributes", "problem_spec", "Problem", "initial_starts", "simulator",
                                           "option_rollouts", "task_rollouts", "edge_env"]
    assert check_family("ant", JOBS / "ant_maze_smoke.toml")[-1] == "edge_env"
    assert check_learner("ars", TINY) == ["attributes", "train", "state round trip", "determinism", "second round"]
    assert check_learner("td3", JOBS / "nine_rooms_td3_smoke.toml")[-1] == "second round"


def test_a_plug_in_family_conforms_and_check_runs_the_kit_by_itself(registered, tmp_path):
    registered(FAMILIES, "corridor", AAVICorridor)
    task = tmp_path / "corridor.toml"
    task.write_text(TINY.read_text().replace('kind = "rooms"', 'kind = "corridor"'))
    res = CliRunner().invoke(main, ["check", str(task)])
    assert res.exit_code == 0, res.output
    assert "conformance: family corridor ok" in res.output and "conformance: learner ars ok" in res.output


@pytest.mark.parametrize(("family", "message"), [
    (CorridorFamily, "CorridorFamily.algorithms: lists hiro, whose final task needs goal_space"),
    (NowhereEpisodesFamily, "NowhereEpisodes.option_rollouts: ends its episodes elsewhere than the generic"),
    (ListStartsFamily, "ListStarts.initial_starts: returned a list, not a numpy array"),
    (LongEpisodesFamily, "LongEpisodes.option_rollouts.steps: ranges"),
])
def test_a_broken_family_is_named_in_one_line(registered, tmp_path, family, message):
    registered(FAMILIES, "broken", family)
    with pytest.raises(ConformanceError, match=message):
        check_family("broken", TINY)
    task = tmp_path / "broken.toml"
    task.write_text(TINY.read_text().replace('kind = "rooms"', 'kind = "broken"'))
    res = CliRunner().invoke(main, ["check", str(task)])
    assert res.exit_code == 2 and message in res.output
    assert res.output.strip().splitlines()[-1].startswith("avi-orch: error: conformance of family 'broken'")


def test_a_learner_whose_state_the_store_cannot_read_back_is_named(registered):
    registered(LEARNERS, "numpy-ars", NumpyStateLearner)
    message = r"NumpyStateLearner\.train: the learner state payload\['extra'\]: a numpy"
    with pytest.raises(ConformanceError, match=message):
        check_learner("numpy-ars", TINY)
