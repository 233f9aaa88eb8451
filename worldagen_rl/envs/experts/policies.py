"""Running a scripted expert as a TorchRL policy: in-process, or as a transform inside env workers.

* :class:`ExpertPolicy` (in-process env): a TensorDictModule-like callable
  that writes ``"action"`` (clean action plus optional execution noise) and
  the clean label under :data:`~worldagen_rl.envs.experts.base.EXPERT_ACTION_KEY`.
* :class:`ExpertAction` (a :class:`~torchrl.envs.transforms.Transform`):
  appended to an env (inside a ``ParallelEnv`` worker too), it writes the
  expert's next action at reset and after every step; :class:`CopyExpertAction`
  is the matching policy that copies it to ``"action"`` (plus optional noise).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Transform

from worldagen_rl.envs.experts.base import EXPERT_ACTION_KEY, make_expert
from worldagen_rl.envs.registry import make_env


def _base_env(env):
    return env.base_env if hasattr(env, "base_env") else env


def _sim_env_of(env):
    sim_env = getattr(_base_env(env), "sim_env", None)
    if sim_env is None:
        raise TypeError(
            f"{type(_base_env(env)).__name__} exposes no `sim_env`: scripted experts read the raw "
            "simulator (robosuite env or gymnasium .unwrapped env) through base_env.sim_env"
        )
    return sim_env


def infer_env_name(env) -> str:
    """The registry name of one of our envs (``"robosuite/Lift"``, ``"gym/FetchPush"``).

    Raises:
        ValueError: when ``env`` is not a robosuite or Fetch env of this toolkit.

    Examples:
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> infer_env_name(GymRoboticsEnv("FetchReach-v4"))
        'gym/FetchReach'
    """
    base = _base_env(env)
    task = getattr(base, "task", None)
    if task is not None and hasattr(task, "name") and hasattr(base, "sim_env"):
        return f"robosuite/{task.name}"
    spec = getattr(getattr(base, "_env", None), "spec", None)
    if spec is not None and spec.id:
        return f"gym/{spec.id.split('-v')[0]}"
    raise ValueError(f"cannot tell the registry name of {type(base).__name__}; pass env_name=")


class ExpertPolicy(TensorDictModuleBase):
    """A scripted expert as a policy for an in-process env (TensorDictModule-like).

    Reads the simulator behind ``env`` (``env.base_env.sim_env``), writes the
    expert's clean action under ``expert_key`` and the executed action
    (:attr:`~worldagen_rl.envs.experts.base.ScriptedExpert.executed`, the clean action unless the expert
    steers a recovery, plus Gaussian noise of std ``noise_std``, clipped to [-1, 1])
    under ``"action"``. A new episode is noticed from the simulator's clock,
    so ``env.rollout(n, policy)`` works across resets. Not picklable into
    worker processes: there, use :class:`ExpertAction` + :class:`CopyExpertAction`.

    Args:
        env: one of our envs (``make_env(...)``), transformed or not.
        env_name: registry name of its expert; inferred from ``env`` when
            ``None``. Defaults to ``None``.

    Keyword Args:
        seed: seed of the expert's and the noise's randomness. Defaults to ``0``.
        noise_std: std of the execution noise. Defaults to ``0.0``.
        action_key: where the executed action goes. Defaults to ``"action"``.
        expert_key: where the clean label goes. Defaults to :data:`EXPERT_ACTION_KEY`.
        expert_kwargs: more keyword arguments for the expert (e.g. ``missed_grasps``).
            Defaults to ``None``.

    Examples:
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> env = GymRoboticsEnv("FetchReach-v4")
        >>> policy = ExpertPolicy(env, "gym/FetchReach", noise_std=0.1)
        >>> td = env.rollout(3, policy, break_when_any_done=False)
        >>> td["expert", "action"].shape
        torch.Size([3, 4])
    """

    def __init__(
        self,
        env,
        env_name: str | None = None,
        *,
        seed: int = 0,
        noise_std: float = 0.0,
        action_key="action",
        expert_key=EXPERT_ACTION_KEY,
        expert_kwargs: dict | None = None,
    ) -> None:
        super().__init__()
        if noise_std < 0:
            raise ValueError(f"ExpertPolicy: noise_std={noise_std} must be >= 0")
        self.__dict__["env"] = env  # a reference, not a submodule of the policy
        self.env_name = env_name if env_name is not None else infer_env_name(env)
        self.expert = make_expert(self.env_name, seed=seed, **(expert_kwargs or {}))
        self.noise_std = float(noise_std)
        self._rng = np.random.default_rng([seed, 7])
        self.action_key = action_key
        self.expert_key = expert_key
        self.in_keys: list = []
        self.out_keys = [action_key, expert_key]

    def reset(self) -> None:
        """Start a new episode now (the clock check does this by itself)."""
        self.expert.reset()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        clean = self.expert.act(_sim_env_of(self.env))
        executed = self.expert.executed
        if self.noise_std > 0:
            executed = np.clip(executed + self._rng.normal(0.0, self.noise_std, clean.shape), -1.0, 1.0)
        device = tensordict.device
        tensordict.set(self.expert_key, torch.as_tensor(clean, dtype=torch.float32, device=device))
        tensordict.set(self.action_key, torch.as_tensor(executed, dtype=torch.float32, device=device))
        return tensordict


class ExpertAction(Transform):
    """Writes a scripted expert's next action under :data:`EXPERT_ACTION_KEY` at reset and after each step.

    Append it to an env (inside each ``ParallelEnv`` worker, so the expert
    lives next to its simulator); the policy then only copies the label to
    ``"action"`` (:class:`CopyExpertAction`). The expert reads
    ``parent.base_env.sim_env``; it is reset at every env reset, and its own
    randomness runs on from ``seed`` across episodes.

    Args:
        env_name: registry name of the env, e.g. ``"robosuite/Lift"``.
        seed: seed of the expert's randomness. Defaults to ``0``.

    Keyword Args:
        out_key: where the label goes. Defaults to :data:`EXPERT_ACTION_KEY`.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from worldagen_rl.envs.gym_robotics import GymRoboticsEnv
        >>> env = TransformedEnv(GymRoboticsEnv("FetchReach-v4"), ExpertAction("gym/FetchReach", seed=1))
        >>> td = env.rollout(3, CopyExpertAction())
        >>> bool((td["action"] == td["expert", "action"]).all())
        True
    """

    def __init__(self, env_name: str, seed: int = 0, *, out_key=EXPERT_ACTION_KEY) -> None:
        super().__init__(in_keys=[], out_keys=[out_key])
        self.env_name = env_name
        self.seed = int(seed)
        self.expert = make_expert(env_name, seed=self.seed)
        self.out_key = out_key

    def _label(self, out: TensorDictBase) -> TensorDictBase:
        action = self.expert.act(_sim_env_of(self.parent))
        out.set(self.out_key, torch.as_tensor(action, dtype=torch.float32, device=out.device))
        return out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self.expert.reset()
        return self._label(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._label(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        action_spec = self.parent.full_action_spec["action"]
        if action_spec.shape[-1] != self.expert.action_dim:
            raise ValueError(
                f"ExpertAction({self.env_name!r}): the env's action has {action_spec.shape[-1]} "
                f"entries, the expert writes {self.expert.action_dim}"
            )
        observation_spec[self.out_key] = action_spec.clone()
        return observation_spec


class CopyExpertAction(TensorDictModuleBase):
    """Policy that executes the label :class:`ExpertAction` wrote, plus optional noise.

    Args:
        noise_std: std of the Gaussian execution noise (the result is clipped
            to [-1, 1]). Defaults to ``0.0``.

    Keyword Args:
        in_key: the label. Defaults to :data:`EXPERT_ACTION_KEY`.
        out_key: the executed action. Defaults to ``"action"``.
        generator: torch generator for the noise. Defaults to ``None``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("expert", "action"): torch.zeros(2, 7)}, batch_size=[2])
        >>> CopyExpertAction(noise_std=0.1)(td)["action"].shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        noise_std: float = 0.0,
        *,
        in_key=EXPERT_ACTION_KEY,
        out_key="action",
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if noise_std < 0:
            raise ValueError(f"CopyExpertAction: noise_std={noise_std} must be >= 0")
        self.noise_std = float(noise_std)
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        label = tensordict.get(self.in_keys[0], None)
        if label is None:
            raise KeyError(
                f"CopyExpertAction: no {self.in_keys[0]!r} in the tensordict; append "
                "ExpertAction(env_name) to the env (inside each worker)"
            )
        action = label
        if self.noise_std > 0:
            noise = torch.randn(label.shape, generator=self.generator, dtype=label.dtype, device=label.device)
            action = (label + self.noise_std * noise).clamp(-1.0, 1.0)
        tensordict.set(self.out_keys[0], action)
        return tensordict


class ExpertEnvFactory:
    """Picklable env factory for worker processes: ``make_env(env_name, **env_kwargs)`` + :class:`ExpertAction`.

    Args:
        env_name: registry name, e.g. ``"robosuite/Lift"``.
        seed: seed of the expert's randomness. Defaults to ``0``.
        **env_kwargs: passed to :func:`~worldagen_rl.envs.registry.make_env`.

    Examples:
        >>> factory = ExpertEnvFactory("gym/FetchReach", cameras=())
        >>> env = factory()
        >>> env.rollout(2, CopyExpertAction(), break_when_any_done=False)["expert", "action"].shape
        torch.Size([2, 4])
        >>> env.close()
    """

    def __init__(self, env_name: str, seed: int = 0, **env_kwargs) -> None:
        self.env_name = env_name
        self.seed = int(seed)
        self.env_kwargs = env_kwargs

    def __call__(self):
        env = make_env(self.env_name, **self.env_kwargs)
        return TransformedEnv(env, ExpertAction(self.env_name, self.seed))

