"""The expert interface and the registry: every task has an expert, and a family plugs in by registering."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _experts_util import ALL_TASKS
from tensordict import TensorDict

from worldagen_rl.envs.experts import (
    ScriptedExpert,
    list_experts,
    make_expert,
    register_expert,
    takes_missed_grasps,
)
from worldagen_rl.envs.experts import base


@pytest.fixture
def registry(monkeypatch):
    """A copy of the registry for the test to write into; the real one is back afterwards."""
    monkeypatch.setattr(base, "_EXPERTS", dict(base._EXPERTS))
    return base._EXPERTS


#: the LIBERO suites with an expert (their simulator lives in the LIBERO venv; the experts import without it);
#: LIBERO-Goal's serves its pick-and-place tasks
LIBERO_SUITES = ("libero/libero_goal", "libero/libero_object", "libero/libero_spatial")


def test_every_task_has_an_expert():
    assert sorted(ALL_TASKS + LIBERO_SUITES) == list_experts()


def test_unknown_env_names_the_env():
    with pytest.raises(ValueError, match="robosuite/Nope"):
        make_expert("robosuite/Nope")


def test_a_new_family_plugs_in_by_registering(registry):
    @register_expert
    class ReachAndMiss(ScriptedExpert):
        env_name = "toy/ReachAndMiss"
        action_dim = 3
        shows_missed_grasps = True

        def __init__(self, seed: int = 0, *, randomize: bool = True, missed_grasps: float = 0.0) -> None:
            self.missed_grasps = missed_grasps
            super().__init__(seed, randomize=randomize)

        def _act(self, sim_env):
            return np.full(self.action_dim, 2.0)  # clipped to 1 by act()

    assert "toy/ReachAndMiss" in list_experts() and takes_missed_grasps("toy/ReachAndMiss")
    expert = make_expert("toy/ReachAndMiss", seed=1, missed_grasps=0.25)
    assert isinstance(expert, ReachAndMiss) and expert.missed_grasps == 0.25

    class _Sim:  # what act() reads of a robosuite simulator: its clock
        class sim:
            class data:
                time = 0.0

    assert expert.act(_Sim).tolist() == [1.0, 1.0, 1.0]


def test_register_expert_refuses_a_second_expert_and_a_nameless_one(registry):
    with pytest.raises(ValueError, match="robosuite/Lift.*LiftExpert"):

        @register_expert
        class OtherLift(ScriptedExpert):
            env_name = "robosuite/Lift"

    with pytest.raises(ValueError, match="sets no env_name"):

        @register_expert
        class Nameless(ScriptedExpert):
            pass

    assert registry["robosuite/Lift"].__name__ == "LiftExpert"


def test_only_the_lift_and_libero_experts_take_missed_grasps():
    assert [name for name in list_experts() if takes_missed_grasps(name)] == [*LIBERO_SUITES, "robosuite/Lift"]
    assert not takes_missed_grasps("robosuite/Nope")


def test_expert_notices_a_new_episode(lift_env):
    expert = make_expert("robosuite/Lift", seed=0)
    sim = lift_env.sim_env  # make_env returns the RobosuiteEnv itself when there is no shift
    lift_env.set_seed(1)
    lift_env.reset()
    for _ in range(40):
        lift_env.step(TensorDict({"action": torch.as_tensor(expert.act(sim))}, []))
    assert expert.phase != "approach"
    lift_env.reset()  # no expert.reset(): the simulator's clock went back
    expert.act(sim)
    assert expert.phase == "approach" and expert.t == 1
