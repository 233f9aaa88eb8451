"""Scripted experts: waypoint controllers on privileged simulator state.

An expert reads the raw simulator (``base_env.sim_env`` of our envs: the
robosuite env object, or the ``.unwrapped`` gymnasium Fetch env) and returns
the action a learned policy would send, in the toolkit's layout:

* robosuite (Panda, OSC_POSE, ``controller="BASIC"``): 7 floats in [-1, 1],
  position delta (3, 1 = 5 cm), axis-angle delta in the world frame
  (3, 1 = 0.5 rad), gripper (+1 close, -1 open);
* Fetch: 4 floats in [-1, 1], position delta (3, 1 = 5 cm), gripper in the
  toolkit's convention (+1 close, -1 open; the env's transform flips
  Fetch's native sign).

Every expert is a small phase machine whose transitions look at the state,
never at the clock alone, so it recovers when it is driven with noisy
executed actions (label the clean action, execute ``clean + noise``) and
retries a missed grasp. Each episode draws a little randomness (speed,
heights, grasp offsets, waiting times) from the expert's seed, so
demonstrations are not identical.

The package, one module per family:

* :mod:`~worldagen_rl.envs.experts.base`: :class:`ScriptedExpert`, the label
  keys, and the registry (:func:`register_expert`, :func:`make_expert`,
  :func:`list_experts`, :func:`takes_missed_grasps`);
* :mod:`~worldagen_rl.envs.experts.panda`: the Panda under OSC_POSE (frames,
  rotations, :class:`~worldagen_rl.envs.experts.panda.PandaExpert`);
* the robosuite tasks: :mod:`~worldagen_rl.envs.experts.lift` (with its
  missed grasps), :mod:`~worldagen_rl.envs.experts.pick_place` (Stack,
  PickPlaceCan, PickPlace), :mod:`~worldagen_rl.envs.experts.door`,
  :mod:`~worldagen_rl.envs.experts.nut_assembly`;
* :mod:`~worldagen_rl.envs.experts.fetch`: gymnasium-robotics Fetch;
* :mod:`~worldagen_rl.envs.experts.libero`: LIBERO-Object and LIBERO-Spatial
  (one pick-and-place expert reading the task's BDDL goal);
* :mod:`~worldagen_rl.envs.experts.policies`: an expert as a TorchRL policy,
  :class:`ExpertPolicy` in-process, or :class:`ExpertAction` (a transform
  inside each env worker) with :class:`CopyExpertAction`.

A new family is a module here whose experts are decorated with
:func:`register_expert` (a :class:`ScriptedExpert` subclass with its
``env_name``), imported below so that the registry is complete as soon as
this package is.

Examples:
    >>> from worldagen_rl.envs.experts import make_expert, list_experts
    >>> "robosuite/Lift" in list_experts()
    True
    >>> expert = make_expert("gym/FetchReach", seed=0)
    >>> expert.action_dim
    4
"""

from worldagen_rl.envs.experts.base import (
    EXPERT_ACTION_KEY,
    EXPERT_EXECUTED_KEY,
    ScriptedExpert,
    list_experts,
    make_expert,
    register_expert,
    takes_missed_grasps,
)
from worldagen_rl.envs.experts.door import DoorExpert
from worldagen_rl.envs.experts.fetch import FetchPickAndPlaceExpert, FetchPushExpert, FetchReachExpert
from worldagen_rl.envs.experts.libero import LiberoGoalExpert, LiberoObjectExpert, LiberoSpatialExpert
from worldagen_rl.envs.experts.lift import LiftExpert
from worldagen_rl.envs.experts.nut_assembly import NutAssemblyRoundExpert
from worldagen_rl.envs.experts.pick_place import PickPlaceCanExpert, PickPlaceChainExpert, StackExpert
from worldagen_rl.envs.experts.policies import (
    CopyExpertAction,
    ExpertAction,
    ExpertEnvFactory,
    ExpertPolicy,
    infer_env_name,
)

__all__ = [
    "EXPERT_ACTION_KEY",
    "EXPERT_EXECUTED_KEY",
    "CopyExpertAction",
    "DoorExpert",
    "ExpertAction",
    "ExpertEnvFactory",
    "ExpertPolicy",
    "FetchPickAndPlaceExpert",
    "FetchPushExpert",
    "FetchReachExpert",
    "LiberoGoalExpert",
    "LiberoObjectExpert",
    "LiberoSpatialExpert",
    "LiftExpert",
    "NutAssemblyRoundExpert",
    "PickPlaceCanExpert",
    "PickPlaceChainExpert",
    "ScriptedExpert",
    "StackExpert",
    "infer_env_name",
    "list_experts",
    "make_expert",
    "register_expert",
    "takes_missed_grasps",
]
