"""The run's TorchRL logger (``logger.backend``) and the episode clips it takes as videos.

Pretraining, evaluation and TTT each log to their own experiment of one
logger folder, ``out/logs``; :func:`log_clips` leaves the videos out, said
once, where the backend's video package is not installed.
"""

from __future__ import annotations

import importlib.util
import weakref
from pathlib import Path

import torch

from worldagen_rl.recipe import LoggerConfig, check_logger


def make_logger(logger_cfg: LoggerConfig, out: Path, experiment: str = "pretrain"):
    """A TorchRL logger (``logger.backend``: csv, tensorboard, wandb or mlflow) in ``out/logs``, or ``None`` when off.

    The csv logger keeps videos as mp4 where torchcodec is installed, else as ``.pt`` tensors.
    mlflow tracks into the SQLite database ``out/logs/mlflow.db`` (mlflow 3.10 takes no
    file store any more), its artifacts under ``out/logs/mlflow``. A backend whose
    package is not installed is a :class:`~worldagen_rl.recipe.RecipeError` naming it
    (:func:`~worldagen_rl.recipe.check_logger`).

    Pretraining, evaluation and TTT each log to their own experiment
    (``out/logs/pretrain``, ``out/logs/eval``, ``out/logs/ttt`` for csv and
    tensorboard; runs of that name in ``logger.project`` for wandb).

    Examples:
        >>> import tempfile
        >>> from worldagen_rl.recipe import LoggerConfig
        >>> out = Path(tempfile.mkdtemp())
        >>> logger = make_logger(LoggerConfig(backend="csv", project="p"), out, "eval")
        >>> logger.log_scalar("robosuite/Lift/success", 0.5, step=3)
        >>> (out / "logs" / "eval" / "scalars" / "robosuite" / "Lift" / "success.csv").read_text().strip()
        '3,0.5'
    """
    if not logger_cfg.backend:
        return None
    from torchrl.record.loggers import CSVLogger, MLFlowLogger, get_logger

    check_logger(logger_cfg, "recipe")

    if logger_cfg.backend == "csv":
        # TorchRL's get_logger asks for mp4, which needs torchcodec; without it the videos are
        # kept as uint8 tensors (.pt), so the logger still holds them (eval writes mp4 files too)
        mp4 = importlib.util.find_spec("torchcodec") is not None
        return CSVLogger(exp_name=experiment, log_dir=str(out / "logs"), video_format="mp4" if mp4 else "pt")
    if logger_cfg.backend == "mlflow":
        logs = (out / "logs").resolve()
        logs.mkdir(parents=True, exist_ok=True)
        return MLFlowLogger(exp_name=experiment, tracking_uri=f"sqlite:///{logs / 'mlflow.db'}",
                            artifact_location=(logs / "mlflow").as_uri())
    return get_logger(logger_cfg.backend, logger_name=str(out / "logs"), experiment_name=experiment,
                      **({"project": logger_cfg.project} if logger_cfg.backend == "wandb" else {}))


_SAID = weakref.WeakSet()  # the loggers that said already that they cannot take videos


def _video_module(logger) -> str | None:
    """The package a logger's ``log_video`` needs (``None``: none)."""
    if type(logger).__name__ == "CSVLogger":
        return "torchcodec" if getattr(logger, "video_format", None) == "mp4" else None
    if type(logger).__name__ == "MLFlowLogger":
        return "torchcodec"
    return "moviepy"  # tensorboard and wandb encode with it


def log_clips(logger, name: str, clips, step: int | None = None, fps: int = 20) -> int:
    """Log episode clips (uint8 ``[T, H, W, 3]`` arrays) as videos ``<name>/episode_<i>`` (``Logger.log_video``).

    The csv logger writes them under ``videos/`` (mp4 through torchcodec);
    tensorboard and wandb need moviepy. Without the package the clips are left
    out of the logger, said once (the mp4 files of ``save_videos`` do not need it).

    Returns:
        the number of clips logged.

    Examples:
        >>> import tempfile, numpy as np
        >>> from torchrl.record.loggers import CSVLogger
        >>> logger = CSVLogger("eval", log_dir=tempfile.mkdtemp(), video_format="pt")
        >>> log_clips(logger, "toy/Reach", [np.zeros((4, 8, 8, 3), np.uint8)], step=2)
        1
    """
    if logger is None or not clips:
        return 0
    needed = _video_module(logger)
    if needed is not None and importlib.util.find_spec(needed) is None:
        if logger not in _SAID:
            _SAID.add(logger)
            print(f"{type(logger).__name__}: videos not logged ({needed} is not installed)")
        return 0
    for i, clip in enumerate(clips):
        video = torch.as_tensor(clip).permute(0, 3, 1, 2).unsqueeze(0)  # [1, T, C, H, W]
        logger.log_video(f"{name}/episode_{i}", video, step=step, fps=fps)
    return len(clips)


__all__ = ["log_clips", "make_logger"]
