"""The vocabulary's registries (``common.vocabulary``): one place per kind of name, everything derived.

The proof that adding a learner is one new module and one registry line: a throwaway learner written to a
temporary folder and registered is offered by the command lines, accepted by the wire and the configs,
learned with by the loop, and planned by the experiments; unregistered, it is refused again everywhere.
"""

from __future__ import annotations

import dataclasses
import textwrap
from pathlib import Path

import pytest
from pydantic import ValidationError

from avatar_station.config import AvatarConfig
from avatar_station.experiments import cli as experiment_cli
from avatar_station.experiments.sweeps import REDUCED, plan
from avatar_station.grasp_task import JOB_FIELDS, TASK_FIELDS, GraspLearning
from avatar_station.learning import LearningLoop, LoopSettings, learner_implementation
from avatar_station.learning.viapoint import standard_problem
from common import codec
from common.messages import JobRequest, TaskSettings
from common.scene import OBJECTS, resolve_object
from common.scripted_operator import scripted_demo
from common.vocabulary import (
    FINAL_STATES,
    LEARNERS,
    OBJECT_KINDS,
    SCENE_KINDS,
    Exploration,
    JobState,
    Learner,
    Registry,
    SceneKind,
    UnknownName,
)
from input_station import device
from input_station import scenario as scenario_cli
from input_station.config import InputConfig
from input_station.demo_files import encode_job

# A learner that is not part of the project: it moves the policy a fraction of the way towards the
# cheapest roll-out (weights and goal). Its module follows the learner contract: SETTINGS and UPDATE.
GREEDY = textwrap.dedent(
    '''
    """Greedy: step towards the cheapest roll-out."""
    from dataclasses import dataclass

    from avatar_station.learning import Policy, total_costs


    @dataclass(frozen=True)
    class GreedySettings:
        step: float = 0.5


    def greedy_update(policy, rollouts, costs, basis, settings):
        best = int(total_costs(rollouts, costs, basis).argmin())
        weights = policy.weights + settings.step * (rollouts.weights[best] - policy.weights)
        goal = policy.goal + settings.step * (rollouts.goals[best] - policy.goal)
        return Policy(weights, goal)


    SETTINGS = GreedySettings
    UPDATE = greedy_update
    '''
)


@pytest.fixture
def greedy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Learner:
    """The throwaway learner's module on the path (the one new module); the registry line is the
    ``LEARNERS.registered`` in each test."""
    (tmp_path / "mmt_greedy_learner.py").write_text(GREEDY, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    return Learner(
        name="greedy", label="Greedy", module="mmt_greedy_learner", learns_goal=False, color="#000000"
    )


def _request(learner_name: str) -> JobRequest:
    return encode_job(
        scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0, 0, 0], task=TaskSettings(learner=learner_name)
    )


def test_a_registered_learner_is_offered_by_every_command_line(greedy: Learner) -> None:
    with LEARNERS.registered(greedy):
        assert scenario_cli._parser().parse_args(["run", "lan", "--learner", "greedy"]).learner == "greedy"
        replay = device._parser().parse_args(["replay", "--scripted", "box", "--learner", "greedy"])
        assert replay.learner == "greedy"
        assert experiment_cli.parser().parse_args(["curve", "--learners", "greedy,pi2"]).learners == (
            "greedy",
            "pi2",
        )
    with pytest.raises(SystemExit):  # gone again
        scenario_cli._parser().parse_args(["run", "lan", "--learner", "greedy"])
    with pytest.raises(SystemExit):
        experiment_cli.parser().parse_args(["curve", "--learners", "greedy"])


def test_a_registered_learner_is_accepted_by_the_wire_and_the_configs(greedy: Learner) -> None:
    with LEARNERS.registered(greedy):
        assert InputConfig.model_validate({"task": {"learner": "greedy"}}).task.learner == "greedy"
        request = _request("greedy")
        data = codec.encode(request)
        assert codec.decode(data, expect=JobRequest).task.learner == "greedy"
        assert "greedy" in TaskSettings.model_json_schema()["properties"]["learner"]["enum"]
    with pytest.raises(ValidationError) as refused:
        TaskSettings(learner="greedy")
    assert refused.value.errors()[0]["type"] == "literal_error"  # the code the wire always gave
    with pytest.raises(codec.WireError) as wire:
        codec.decode(data, expect=JobRequest)
    assert wire.value.reason == codec.Reason.INVALID and wire.value.field == "task.learner"
    assert "greedy" not in TaskSettings.model_json_schema()["properties"]["learner"]["enum"]


def test_a_registered_learner_learns_in_the_loop_with_its_capabilities(greedy: Learner) -> None:
    dmp, task = standard_problem()
    with LEARNERS.registered(greedy):
        impl = learner_implementation("greedy")
        assert impl.entry == greedy and impl.settings.__name__ == "GreedySettings"
        loop = LearningLoop(dmp, task, LoopSettings(learner="greedy", max_updates=20), seed=1)
        result = loop.run(max_steps=12)
        costs = [h.mean_cost for h in result.history]
        assert costs[-1] < 0.5 * costs[0], "the greedy learner must reduce the via-point cost"
        # Its capabilities are read from its entry: it cannot learn the goal, so a job asking for goal
        # learning with it learns the shape only, and the loop refuses goal learning.
        settings = GraspLearning.from_task(TaskSettings(learner="greedy"), world="true", max_updates=5)
        loop_settings = settings.loop_settings()
        assert loop_settings.learner == "greedy" and not loop_settings.exploration.learn_goal
        with pytest.raises(ValueError, match="Greedy learns the shape only"):
            LoopSettings(learner="greedy", exploration=loop_settings.exploration.__class__(learn_goal=True))
        # The experiments' sweeps run every registered learner unless told otherwise.
        assert "greedy" in {spec.learner for spec in plan(["curve"], REDUCED, "floating")}
    assert "greedy" not in {spec.learner for spec in plan(["curve"], REDUCED, "floating")}
    with pytest.raises(ValueError, match="learner must be one of"):
        LoopSettings(learner="greedy")


def test_learner_capabilities_replace_name_checks() -> None:
    enac = LEARNERS["enac"]
    assert enac.explores is Exploration.ACTIONS and enac.learns_goal and enac.min_rollouts == 2
    assert all(LEARNERS[n].explores is Exploration.PARAMETERS for n in ("pi2", "pibb", "power"))
    with pytest.raises(ValueError, match="eNAC needs at least 2 roll-outs"):
        LoopSettings(learner="enac", n_rollouts=1)
    assert GraspLearning.from_task(TaskSettings(learner="enac")).learn_goal is True
    assert GraspLearning.from_task(TaskSettings(learner="power")).learn_goal is True


def test_the_wire_names_of_the_learning_settings_are_mapped_once() -> None:
    """``TaskSettings`` keeps its schema-version-1 field names; every one of them is either mapped to the
    project's name (``GraspLearning``, the loop and the experiments) or belongs to the job."""
    wire = set(TaskSettings.model_fields)
    assert wire == set(TASK_FIELDS) | JOB_FIELDS and not set(TASK_FIELDS) & JOB_FIELDS
    assert set(TASK_FIELDS.values()) <= {f.name for f in dataclasses.fields(GraspLearning)}
    task = TaskSettings(
        learner="pibb",
        max_updates=17,
        rollouts_per_update=5,
        goal_learning=False,
        exploration_position=0.02,
        exploration_orientation=0.03,
        exploration_goal=0.05,
        learning_world="randomized",
    )
    learning = GraspLearning.from_task(task)
    assert (learning.learner, learning.max_updates, learning.n_rollouts, learning.learn_goal) == (
        "pibb",
        17,
        5,
        False,
    )
    assert (learning.shape_std, learning.shape_angle_std, learning.goal_std, learning.world) == (
        0.02,
        0.03,
        0.05,
        "randomized",
    )
    replan = GraspLearning.from_task(task, world="true", learn_goal=True, max_updates=40)
    assert (replan.world, replan.learn_goal, replan.max_updates, replan.goal_std) == ("true", True, 40, 0.05)
    exploration = learning.loop_settings().exploration
    assert exploration.shape_std == (0.02, 0.02, 0.02, 0.03, 0.03, 0.03)
    assert replan.loop_settings().exploration.goal_std == (0.05, 0.05, 0.01, 0.0, 0.0, 0.0)


def test_a_module_that_breaks_the_learner_contract_is_refused_clearly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "mmt_not_a_learner.py").write_text("SETTINGS = 3\n", encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    broken = Learner(name="broken", module="mmt_not_a_learner")
    with LEARNERS.registered(broken), pytest.raises(TypeError, match="must define SETTINGS"):
        learner_implementation("broken")


def test_registry_names_errors_and_duplicates() -> None:
    registry = Registry("widget", [SceneKind(name="one"), SceneKind(name="two", label="Two")])
    assert registry.names() == ("one", "two") and "one" in registry and 3 not in registry
    assert registry["two"].label == "Two" and registry["one"].label == "one"
    with pytest.raises(UnknownName, match=r"unknown widget 'three' \(known: one, two\)"):
        registry["three"]
    with pytest.raises(ValueError, match="already registered"):
        registry.register(SceneKind(name="one"))
    with pytest.raises(ValueError, match="must match"):
        SceneKind(name="Has Spaces")
    assert registry.check("one") == "one"
    with pytest.raises(UnknownName):
        registry.check(None)


def test_the_project_registries() -> None:
    assert LEARNERS.names() == ("pi2", "pibb", "power", "enac")
    assert OBJECT_KINDS.names() == ("box", "cylinder", "cube")
    assert SCENE_KINDS.names() == ("floating", "arm")
    assert {s.value for s in FINAL_STATES} == {"succeeded", "failed", "rejected", "cancelled"}
    assert JobState("learning").final is False and JobState.CANCELLED.final
    with pytest.raises(ValidationError):
        AvatarConfig.model_validate({"world": {"scene": "moon"}})
    with pytest.raises(ValidationError):
        AvatarConfig.model_validate({"pipeline": {"replan_world": "dream"}})
    for kind in OBJECT_KINDS:  # every kind the wire accepts has an object in the scene
        assert OBJECTS[resolve_object(kind.name)].shape == kind.shape


def test_the_avatar_config_still_reads_the_old_name_of_replan_goal_learning() -> None:
    old = AvatarConfig.model_validate({"pipeline": {"replan_goal_learning": False}})
    assert old.pipeline.replan_learn_goal is False
    assert (
        AvatarConfig.model_validate({"pipeline": {"replan_learn_goal": False}}).pipeline.replan_learn_goal
        is False
    )
    assert AvatarConfig().pipeline.replan_learn_goal is True
