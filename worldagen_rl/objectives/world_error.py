"""The world model's error: one measure, its value always carried with the unit it is in.

Evaluation, TTT, shift detection and their reports all measure how well the
world head predicts the next frames, in one of two units:

* the *pixel MSE* (:data:`PIXEL_MSE`): the mean over cameras of the squared
  error on pixel patches in [0, 1] (``"patch-normalised pixel MSE"`` with
  ``obs_norm="patch"``, where each target patch is normalised first):
  evaluation's ``world_model_error`` (teacher-forced on the rollouts' units)
  and detection's live error (the chunk executor's ``("world", "error")``,
  the same squared error on the frame that came);
* ``loss_obs``: that MSE times ``obs_weight`` (0.1 by default), what the loss
  module returns and TTT optimises: TTT's ``world_model_loss`` figures.

:func:`world_model_error` measures either on unit windows and returns a
:class:`WorldModelError`; :func:`error_unit` names the unit, for a report's
header (:meth:`WorldModelError.header`). The JSON results keep plain numbers
under their keys; the unit is in the tables.

Examples:
    >>> error_unit(), error_unit(weight=0.1), error_unit(obs_norm="patch")
    ('pixel MSE', 'loss_obs (0.1 x pixel MSE)', 'patch-normalised pixel MSE')
    >>> WorldModelError(0.0123, error_unit()).header("world-model error")
    'world-model error (pixel MSE)'
"""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDictBase

from worldagen_rl.objectives.loss import observation_loss

__all__ = ["LOSS_OBS", "PIXEL_MSE", "WorldModelError", "error_unit", "world_model_error"]

#: the unweighted squared error on raw pixel patches in [0, 1]
PIXEL_MSE = "pixel MSE"
#: ``loss_obs`` when the weight it was measured with is not known (a report written from figures alone)
LOSS_OBS = "loss_obs (obs_weight x pixel MSE)"


def error_unit(*, weight: float | None = None, obs_norm: str = "raw") -> str:
    """The unit of a world-model error: the pixel MSE, or ``loss_obs`` (``weight`` times it) with a weight.

    Args:
        weight: the ``obs_weight`` the error is multiplied by (``loss_obs``); ``None``: the unweighted MSE.
        obs_norm: ``"raw"`` or ``"patch"`` (targets normalised per patch), as the loss module's.
    """
    mse = PIXEL_MSE if obs_norm == "raw" else f"patch-normalised {PIXEL_MSE}"
    return mse if weight is None else f"loss_obs ({weight:g} x {mse})"


@dataclass(frozen=True)
class WorldModelError:
    """A world-model error and the unit it is in.

    Attributes:
        value: the error (``None`` where nothing was measured: no window, no world head).
        unit: :func:`error_unit`'s name for it.

    Examples:
        >>> e = WorldModelError(0.00123, "loss_obs (0.1 x pixel MSE)")
        >>> e.value, e.header("loss_obs before")
        (0.00123, 'loss_obs before (loss_obs (0.1 x pixel MSE))')
    """

    value: float | None
    unit: str

    def header(self, name: str) -> str:
        """A report's column header for this error: ``name (unit)``."""
        return f"{name} ({self.unit})"


def world_model_error(loss_module, windows: TensorDictBase | None, *, weighted: bool = False,
                      batch_size: int = 64) -> WorldModelError:
    """The world model's error on unit windows, as the pixel MSE or (``weighted``) as ``loss_obs``.

    Teacher-forced and without gradients (:func:`~worldagen_rl.objectives.loss.observation_loss`):
    the mean of ``loss_obs`` over the windows, divided by the loss module's ``obs_weight`` unless
    ``weighted``.

    Args:
        loss_module: a :class:`~worldagen_rl.objectives.loss.WorldAgenLoss` (its ``obs_weight`` and
            ``obs_norm`` name the unit; a module without ``obs_weight`` measures only ``weighted``,
            in :data:`LOSS_OBS`).
        windows: unit windows ``[W, N]``; ``None``: nothing measured (value ``None``).

    Keyword Args:
        weighted: ``loss_obs`` as the loss returns it (TTT's figures) instead of the pixel MSE.
            Defaults to ``False``.
        batch_size: windows per forward pass. Defaults to ``64``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class Loss(torch.nn.Module):
        ...     obs_weight, obs_norm = 0.5, "raw"
        ...     def forward(self, td):
        ...         return TensorDict(loss_obs=self.obs_weight * td["e"].mean())
        >>> windows = TensorDict(e=torch.full((4, 2), 0.25), batch_size=[4, 2])
        >>> world_model_error(Loss(), windows)
        WorldModelError(value=0.25, unit='pixel MSE')
        >>> world_model_error(Loss(), windows, weighted=True).unit
        'loss_obs (0.5 x pixel MSE)'
    """
    weight = getattr(loss_module, "obs_weight", None)
    if weight is None and not weighted:
        raise ValueError("world_model_error: the loss module has no obs_weight to divide loss_obs by")
    norm = getattr(loss_module, "obs_norm", "raw")
    unit = LOSS_OBS if weighted and weight is None else error_unit(weight=weight if weighted else None, obs_norm=norm)
    if windows is None:
        return WorldModelError(None, unit)
    return WorldModelError(observation_loss(loss_module, windows, batch_size=batch_size,
                                            scale=1.0 if weighted else weight), unit)
