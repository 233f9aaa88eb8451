"""The key layout every part of worldagen_rl agrees on.

Step-level keys are TorchRL's canonical VLA keys (:mod:`torchrl.data.vla`);
everything that is ours and unit-level lives under the root key ``"unit"``
so that it never collides with TorchRL's.

Step level (batch ``[*B]`` for an env, ``[*B, T]`` for a window)::

    observation/image         uint8  [3, H, W]   primary camera, right way up
    observation/wrist_image   uint8  [3, H, W]   wrist camera (where there is one)
    observation/state         float  [S]         robosuite: eef pos 3, axis-angle 3, gripper 1
    observation/vector        float  [D]         optional object poses (never fed by default)
    language_instruction      NonTensor str
    instruction_embedding     float  [E]         written by EncodeInstruction
    action                    float  [A]         last dim is the gripper (+1 close, -1 open); in
                                                 collected demos the expert's clean label
    executed_action           float  [A]         collected demos: what the env executed (the label
                                                 plus noise, or the steered miss); absent where the
                                                 two are the same (converted datasets, rollouts)
    success                   bool   [1]
    subtasks_done             int64  [1]         chained tasks only
    step_count                int64  [1]         step index inside the episode
    episode                   int64  []          episode index (the store's trajectory key)
    render                    bool   [1]         in an action tensordict: whether the observation this
                                                 step returns will be read (absent: True); an env may
                                                 skip its camera render where False, giving its last
                                                 frame again (envs/render.py)

Unit level (batch ``[*B, N]``: N units per window, written by TrajectoryUnits
offline and by UnitHistory online)::

    unit/observation/<camera>   uint8 [n, 3, H, W]   O_i
    unit/observation/state      float [n, S]         S_i
    unit/observation/vector     float [n, D]         optional
    unit/action                 float [m, A]         A_i (unit 0: n actions, padded to m)
    unit/action_is_pad          bool  [m]            True where padded
    unit/executed_action        float [m, A]         optional: what the A_i slots read in training
                                                     (the actions the frames followed); the
                                                     targets stay unit/action
    unit/target/<camera>        uint8 [n, 3, H, W]   world-model target (next unit's O)
    unit/target/vector          float [n, D]         optional
    unit/target_is_pad          bool  []             True where the target does not exist
    unit/is_first               bool  []             the episode's unit 0
    unit/step_count             int64 [1]            episode step at which the unit starts
    unit/is_pad                 bool  []             True for an empty history slot (acting)
    unit/language_instruction   NonTensor str        G_i
    unit/instruction_embedding  float [E]            G_i encoded

Model outputs (batch ``[*B, N]``)::

    unit/pred/action            float [m, A]         arm in [-1, 1] (tanh), gripper in [-1, 1]
    unit/pred/gripper_logit     float [m]
    unit/pred/<camera>          float [n, P, p*p*3]  predicted pixel patches in [0, 1]
    unit/pred/vector            float [n, D]
"""

from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

WRIST_IMAGE_KEY = ("observation", "wrist_image")
VECTOR_KEY = ("observation", "vector")
INSTRUCTION_EMBEDDING_KEY = "instruction_embedding"
SUCCESS_KEY = "success"
SUBTASKS_DONE_KEY = "subtasks_done"
STEP_COUNT_KEY = "step_count"
EPISODE_KEY = "episode"
#: what the env executed at a collected step; ``"action"`` keeps the label (the target)
EXECUTED_ACTION_KEY = "executed_action"
#: written beside ``"action"``: whether the observation this step returns will be read (absent: it will)
RENDER_KEY = "render"

#: camera name (as the model and the units call it) -> step-level key
CAMERA_KEYS = {"image": IMAGE_KEY, "wrist_image": WRIST_IMAGE_KEY}

UNIT = "unit"
NO_LANGUAGE = "no lang"
#: the Panda's finger opening range in metres (two prismatic joints of 0.04 m each): the state's gripper value is
#: ``clip(1 - 2 w / PANDA_FINGER_RANGE, -1, 1)`` of the finger opening ``w`` (+1 closed, -1 open), envs and stores alike
PANDA_FINGER_RANGE = 0.08


def unit_key(*parts: str) -> tuple:
    """The nested key ``("unit", *parts)``.

    Examples:
        >>> unit_key("observation", "image")
        ('unit', 'observation', 'image')
    """
    return (UNIT, *parts)


__all__ = [
    "ACTION_CHUNK_KEY",
    "ACTION_IS_PAD_KEY",
    "ACTION_KEY",
    "CAMERA_KEYS",
    "EPISODE_KEY",
    "EXECUTED_ACTION_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_EMBEDDING_KEY",
    "INSTRUCTION_KEY",
    "NO_LANGUAGE",
    "PANDA_FINGER_RANGE",
    "RENDER_KEY",
    "STATE_KEY",
    "STEP_COUNT_KEY",
    "SUBTASKS_DONE_KEY",
    "SUCCESS_KEY",
    "UNIT",
    "VECTOR_KEY",
    "WRIST_IMAGE_KEY",
    "unit_key",
]
