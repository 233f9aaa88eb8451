"""Gaussian observation noise, the paper's sensor-noise shift.

``ObservationNoise`` adds zero-mean Gaussian noise to observation keys. For
``uint8`` images the standard deviation is in units of pixel intensity
scaled to ``[0, 1]`` (the paper's 0.1 means a tenth of the full range): the
image is mapped to ``[0, 1]``, perturbed, clipped, and re-quantised to
``uint8``. For floating-point keys (the robot state, the vector
observation) the standard deviation is in the key's own units.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data.tensor_specs import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _set_missing_tolerance

from worldagen_rl.keys import CAMERA_KEYS

__all__ = ["ObservationNoise"]


class ObservationNoise(Transform):
    """Adds Gaussian noise to observations, in the env, a replay buffer or a module chain.

    Args:
        std (float or sequence of float): the noise standard deviation, one
            value for every key or one per entry of ``in_keys``. For ``uint8``
            keys it is in units of intensity scaled to ``[0, 1]`` and must lie
            in ``[0, 1]``; for floating-point keys it is in the key's own
            units and must be ``>= 0``.
        in_keys (sequence of NestedKey, optional): the keys to perturb, in
            place. Defaults to every camera of
            :data:`worldagen_rl.keys.CAMERA_KEYS` that the data holds
            (absent cameras are skipped; explicitly named keys must be present).

    Keyword Args:
        seed (int, optional): seeds a private :class:`torch.Generator` so the
            noise is reproducible. Workers of a :class:`~torchrl.envs.ParallelEnv`
            each receive a copy of the same generator, so give each worker its
            own seed (or ``None``) when their noise must differ. Defaults to
            ``None`` (the global torch generator).

    Raises:
        ValueError: a negative ``std``; an image ``std`` outside ``[0, 1]``;
            a ``std`` sequence whose length differs from ``in_keys``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noise = ObservationNoise(0.1, in_keys=[("observation", "image"), ("observation", "state")], seed=0)
        >>> td = TensorDict(
        ...     {("observation", "image"): torch.full((2, 3, 8, 8), 128, dtype=torch.uint8),
        ...      ("observation", "state"): torch.zeros(2, 7)},
        ...     batch_size=[2],
        ... )
        >>> out = noise(td)
        >>> out["observation", "image"].dtype
        torch.uint8
        >>> bool((out["observation", "image"].float() / 255 - 128 / 255).std() > 0.05)
        True
    """

    def __init__(
        self,
        std: float | Sequence[float],
        in_keys: Sequence[NestedKey] | None = None,
        *,
        seed: int | None = None,
    ) -> None:
        self._default_keys = in_keys is None
        if in_keys is None:
            in_keys = list(CAMERA_KEYS.values())
        in_keys = [unravel_key(k) for k in in_keys]
        if isinstance(std, (int, float)):
            stds = [float(std)] * len(in_keys)
        else:
            stds = [float(s) for s in std]
            if len(stds) != len(in_keys):
                raise ValueError(
                    f"ObservationNoise: got {len(stds)} std values for "
                    f"{len(in_keys)} in_keys {in_keys}."
                )
        for key, s in zip(in_keys, stds):
            if not s >= 0:
                raise ValueError(f"ObservationNoise: std={s} for key {key} must be >= 0.")
        super().__init__(in_keys=in_keys, out_keys=list(in_keys))
        self.stds = dict(zip(in_keys, stds))
        self.seed = seed
        self.generator: torch.Generator | None = None
        if seed is not None:
            self.generator = torch.Generator()
            self.generator.manual_seed(seed)
        if self._default_keys:
            self.set_missing_tolerance(True)

    def _noise_like(self, value: torch.Tensor) -> torch.Tensor:
        if self.generator is not None and self.generator.device != value.device:
            self.generator = torch.Generator(value.device)
            self.generator.manual_seed(self.seed)
        dtype = value.dtype if value.dtype.is_floating_point else torch.float32
        return torch.randn(
            value.shape, generator=self.generator, dtype=dtype, device=value.device
        )

    def _perturb(self, key: NestedKey, value: torch.Tensor) -> torch.Tensor:
        std = self.stds[key]
        if value.dtype == torch.uint8:
            if std > 1:
                raise ValueError(
                    f"ObservationNoise: std={std} for uint8 image key {key} must "
                    "lie in [0, 1] (intensity scaled to [0, 1])."
                )
            if std == 0:
                return value
            noisy = value.float().div(255.0) + std * self._noise_like(value)
            return noisy.clamp_(0.0, 1.0).mul_(255.0).round_().to(torch.uint8)
        if not value.dtype.is_floating_point:
            raise TypeError(
                f"ObservationNoise: key {key} has dtype {value.dtype}; only uint8 "
                "images and floating-point observations can be perturbed."
            )
        if std == 0:
            return value
        return value + std * self._noise_like(value)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            value = next_tensordict.get(key, None)
            if value is None:
                if not self.missing_tolerance:
                    raise KeyError(f"ObservationNoise: key {key} not found in {next_tensordict}")
                continue
            next_tensordict.set(key, self._perturb(key, value))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        with _set_missing_tolerance(self, True):
            return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key in self.in_keys:
            if key not in observation_spec.keys(True, True):
                if self._default_keys:
                    continue
                raise KeyError(
                    f"ObservationNoise: key {key} is not in the observation spec "
                    f"{list(observation_spec.keys(True, True))}."
                )
            spec: TensorSpec = observation_spec[key]
            if spec.dtype == torch.uint8:
                if self.stds[key] > 1:
                    raise ValueError(
                        f"ObservationNoise: std={self.stds[key]} for uint8 image key "
                        f"{key} must lie in [0, 1] (intensity scaled to [0, 1])."
                    )
            elif isinstance(spec, Bounded):
                # Noise can leave a float key's bounds: advertise it as unbounded.
                observation_spec[key] = Unbounded(
                    shape=spec.shape, dtype=spec.dtype, device=spec.device
                )
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(std={self.stds}, seed={self.seed})"
