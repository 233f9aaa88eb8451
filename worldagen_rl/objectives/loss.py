"""WorldAgenLoss: the agent and world-model losses of the authors' code, as a TorchRL LossModule.

* ``loss_arm``: smooth L1 on the arm dimensions (weight 1);
* ``loss_gripper``: BCE of the gripper logit against ``g > 0`` (+1 closes; weight 0.01);
* ``loss_obs``: MSE on pixel patches of the next observation chunk, raw
  ([0, 1]) or normalised per patch (MAE / Seer), averaged over cameras
  (weight 0.1, i.e. the authors' 0.1 x 0.5 x (MSE primary + MSE wrist));
  with a vector target (``vector_dim > 0``) its MSE is one more term of
  that mean.

Each weight is applied inside its term, and nothing else is returned under
a key starting with ``"loss"`` (TorchRL's trainer sums every such key); the
weighted sum is under ``"total_loss"``. Padded actions (``action_is_pad``),
missing targets (``target_is_pad``) and empty history slots (``is_pad``) do
not count.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from worldagen_rl.keys import unit_key
from worldagen_rl.models.heads import patchify

__all__ = ["WorldAgenLoss", "observation_loss"]


def _masked_mean(values: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the entries where ``valid`` (broadcast from the left) is True."""
    while valid.ndim < values.ndim:
        valid = valid.unsqueeze(-1)
    valid = valid.expand_as(values).to(values.dtype)
    return (values * valid).sum() / valid.sum().clamp_min(1.0)


class WorldAgenLoss(LossModule):
    """The WorldAgen objective on a batch of units.

    Args:
        model: the :class:`~worldagen_rl.models.WorldAgen` to train (run on the
            batch by :meth:`forward`).

    Keyword Args:
        arm_weight: defaults to ``model.config.arm_weight`` (1.0).
        gripper_weight: defaults to ``model.config.gripper_weight`` (0.01).
        obs_weight: defaults to ``model.config.obs_weight`` (0.1).
        obs_norm: ``"raw"`` or ``"patch"``. Defaults to ``model.config.obs_norm``.

    Returns (from :meth:`forward`) a TensorDict with ``loss_arm``,
    ``loss_gripper`` (when the robot has a gripper), ``loss_obs`` (when the
    world model is on), each already weighted, and ``total_loss``.

    Examples:
        >>> from worldagen_rl.models import WorldAgen, tiny
        >>> model = WorldAgen(tiny(depth=1))
        >>> loss = WorldAgenLoss(model)
        >>> out = loss(model.dummy_input(batch=2))
        >>> sorted(k for k in out.keys() if k.startswith("loss"))
        ['loss_arm', 'loss_gripper', 'loss_obs']
        >>> loss.set_keys(action=("unit", "expert_action"))
        >>> loss.tensor_keys.action
        ('unit', 'expert_action')
    """

    @dataclass
    class _AcceptedKeys:
        """The keys the loss reads; change them with ``set_keys``.

        Attributes:
            action: target actions ``[*B, N, m, A]``. Defaults to ``("unit", "action")``.
            action_is_pad: ``[*B, N, m]``. Defaults to ``("unit", "action_is_pad")``.
            is_pad: empty units ``[*B, N]``. Defaults to ``("unit", "is_pad")``.
            target: root of the world targets (``<target>/<camera>``, uint8
                ``[*B, N, n, 3, H, W]``). Defaults to ``("unit", "target")``.
            target_is_pad: ``[*B, N]``. Defaults to ``("unit", "target_is_pad")``.
            pred_action: ``("unit", "pred", "action")``.
            pred_gripper_logit: ``("unit", "pred", "gripper_logit")``.
            pred: root of the predicted patches. Defaults to ``("unit", "pred")``.
        """

        action: NestedKey = unit_key("action")
        action_is_pad: NestedKey = unit_key("action_is_pad")
        is_pad: NestedKey = unit_key("is_pad")
        target: NestedKey = unit_key("target")
        target_is_pad: NestedKey = unit_key("target_is_pad")
        pred_action: NestedKey = unit_key("pred", "action")
        pred_gripper_logit: NestedKey = unit_key("pred", "gripper_logit")
        pred: NestedKey = unit_key("pred")

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        model,
        *,
        arm_weight: float | None = None,
        gripper_weight: float | None = None,
        obs_weight: float | None = None,
        obs_norm: str | None = None,
    ):
        super().__init__()
        cfg = model.config
        self.model = model
        self.arm_weight = cfg.arm_weight if arm_weight is None else float(arm_weight)
        self.gripper_weight = cfg.gripper_weight if gripper_weight is None else float(gripper_weight)
        self.obs_weight = cfg.obs_weight if obs_weight is None else float(obs_weight)
        self.obs_norm = cfg.obs_norm if obs_norm is None else obs_norm
        if self.obs_norm not in ("raw", "patch"):
            raise ValueError(f"WorldAgenLoss.obs_norm must be 'raw' or 'patch', got {self.obs_norm!r}")
        self.cameras = tuple(cfg.cameras)
        self.gripper = cfg.gripper
        self.world_model = cfg.world_model
        self.patch_size = cfg.patch_size
        self.vector = cfg.vector_dim > 0
        self._set_in_keys()

    def _set_in_keys(self):
        keys = list(self.model.in_keys) + [self.tensor_keys.action]
        if self.world_model:
            keys += [self._camera_key(self.tensor_keys.target, cam) for cam in self.cameras]
        if self.vector:
            keys.append(self._camera_key(self.tensor_keys.target, "vector"))
        self.in_keys = list(dict.fromkeys(keys))
        out = ["loss_arm"] + (["loss_gripper"] if self.gripper else []) + (["loss_obs"] if self.world_model else [])
        self.out_keys = out + ["total_loss"]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    @staticmethod
    def _camera_key(root: NestedKey, camera: str) -> tuple:
        root = (root,) if isinstance(root, str) else tuple(root)
        return (*root, camera)

    def _get(self, td: TensorDictBase, key: NestedKey, optional: bool = False):
        value = td.get(key, None)
        if value is None and not optional:
            raise KeyError(f"WorldAgenLoss: missing {key} in the batch")
        return value

    def obs_targets(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 ``[..., 3, H, W]`` -> target patches ``[..., P, p*p*3]`` (raw or per-patch normalised)."""
        patches = patchify(images.float() / 255.0, self.patch_size)
        if self.obs_norm == "patch":
            mean = patches.mean(-1, keepdim=True)
            var = patches.var(-1, keepdim=True, unbiased=False)
            patches = (patches - mean) / (var + 1e-6).sqrt()
        return patches

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Run the model on the batch and return the loss terms.

        The model runs on a shallow copy of the batch (the caller's TensorDict
        is not written to); predictions already present under
        ``pred_action`` (a model call in the same step) are used as they are.
        """
        keys = self.tensor_keys
        if tensordict.get(keys.pred_action, None) is None:
            tensordict = self.model(tensordict.copy())
        pred = self._get(tensordict, keys.pred_action)
        target = self._get(tensordict, keys.action).to(pred.dtype)
        if pred.shape != target.shape:
            raise ValueError(f"WorldAgenLoss: {keys.pred_action} has shape {list(pred.shape)}, {keys.action} has {list(target.shape)}")
        lead = target.shape[:-2]
        valid = torch.ones(target.shape[:-1], dtype=torch.bool, device=target.device)
        action_pad = self._get(tensordict, keys.action_is_pad, optional=True)
        if action_pad is not None:
            valid = valid & ~action_pad
        unit_pad = self._get(tensordict, keys.is_pad, optional=True)
        unit_ok = torch.ones(lead, dtype=torch.bool, device=target.device)
        if unit_pad is not None:
            unit_ok = ~unit_pad.reshape(lead)
        valid = valid & unit_ok.unsqueeze(-1)

        out = {}
        arm = slice(0, -1) if self.gripper else slice(None)
        arm_err = F.smooth_l1_loss(pred[..., arm], target[..., arm], reduction="none")
        out["loss_arm"] = self.arm_weight * _masked_mean(arm_err, valid)
        if self.gripper:
            logit = self._get(tensordict, keys.pred_gripper_logit)
            closed = (target[..., -1] > 0).to(logit.dtype)
            bce = F.binary_cross_entropy_with_logits(logit, closed, reduction="none")
            out["loss_gripper"] = self.gripper_weight * _masked_mean(bce, valid)
        if self.world_model:
            target_ok = unit_ok
            target_pad = self._get(tensordict, keys.target_is_pad, optional=True)
            if target_pad is not None:
                target_ok = target_ok & ~target_pad.reshape(lead)
            per_camera = []
            for cam in self.cameras:
                images = self._get(tensordict, self._camera_key(keys.target, cam))
                guess = self._get(tensordict, self._camera_key(keys.pred, cam))
                goal = self.obs_targets(images).to(guess.dtype)
                if goal.shape != guess.shape:
                    raise ValueError(
                        f"WorldAgenLoss: prediction for {cam!r} has shape {list(guess.shape)}, "
                        f"its target patches {list(goal.shape)}"
                    )
                per_camera.append(_masked_mean((guess - goal).square(), target_ok))
            if self.vector:
                goal = self._get(tensordict, self._camera_key(keys.target, "vector"))
                guess = self._get(tensordict, self._camera_key(keys.pred, "vector"))
                per_camera.append(_masked_mean((guess - goal.to(guess.dtype)).square(), target_ok))
            out["loss_obs"] = self.obs_weight * torch.stack(per_camera).mean()
        total = sum(out.values())
        return TensorDict({**out, "total_loss": total.detach()}, batch_size=[])


def observation_loss(loss_module, windows: TensorDictBase, *, batch_size: int = 64, key: str = "loss_obs",
                     scale: float = 1.0) -> float:
    """Mean ``loss_obs`` over ``windows`` (in batches, without gradients, model in eval mode).

    The one helper of the world model's figures on windows: TTT's held-out
    loss and early stopping, and evaluation's prediction error
    (``scale=obs_weight``: the unweighted pixel MSE).

    Args:
        loss_module: returns ``key`` for a batch of windows.
        windows: unit windows ``[W, N]``.

    Keyword Args:
        batch_size: windows per forward pass. Defaults to ``64``.
        key: the loss entry. Defaults to ``"loss_obs"``.
        scale: each batch's loss is divided by it (in the loss's dtype) before it is averaged.
            Defaults to ``1.0``.

    Returns:
        the window-weighted mean of the per-batch losses.
    """
    if windows.shape[0] == 0:
        raise ValueError("observation_loss: no windows")
    was_training = loss_module.training
    loss_module.eval()
    total, count = 0.0, 0
    try:
        with torch.no_grad():
            for start in range(0, windows.shape[0], batch_size):
                batch = windows[start : start + batch_size].clone()
                out = loss_module(batch)
                if key not in out.keys():
                    raise KeyError(f"observation_loss: the loss module returned no {key!r}; it returned {sorted(out.keys())}")
                total += float(out.get(key) / scale) * batch.shape[0]
                count += batch.shape[0]
    finally:
        loss_module.train(was_training)
    return total / count
