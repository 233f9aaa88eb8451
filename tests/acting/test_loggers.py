"""The metrics loggers a recipe picks (``logger.backend``): TorchRL's, mlflow's included, and a missing package said in one line."""

import importlib.machinery
import sys
import types
from pathlib import Path

import pytest

from worldagen_rl.recipe import LoggerConfig, RecipeError, check_logger, load_recipe
from worldagen_rl.acting.loggers import make_logger


@pytest.fixture
def fake_mlflow(monkeypatch):
    """A stand-in for the mlflow package (not installed here) that records what TorchRL's MLFlowLogger asks of it."""
    import torchrl.record.loggers.mlflow as torchrl_mlflow

    calls = []
    module = types.ModuleType("mlflow")
    module.__spec__ = importlib.machinery.ModuleSpec("mlflow", None)
    module.set_tracking_uri = lambda uri: calls.append(("tracking_uri", uri))
    module.get_experiment_by_name = lambda name: None
    module.create_experiment = lambda **kw: calls.append(("create", kw)) or "7"
    module.start_run = lambda experiment_id: calls.append(("start_run", experiment_id)) or object()
    module.set_experiment = lambda experiment_id: None
    module.log_metric = lambda key, value, step=None: calls.append(("metric", key, value, step))
    monkeypatch.setitem(sys.modules, "mlflow", module)
    monkeypatch.setattr(torchrl_mlflow, "_has_mlflow", True)
    return calls


def test_the_recipe_admits_mlflow():
    assert load_recipe(None, ["logger.backend=mlflow"]).logger.backend == "mlflow"
    with pytest.raises(RecipeError, match="logger.backend"):
        load_recipe(None, ["logger.backend=neptune"])


def test_mlflow_builds_torchrls_mlflow_logger_in_the_run_folder(tmp_path, fake_mlflow):
    from torchrl.record.loggers import MLFlowLogger

    logger = make_logger(LoggerConfig(backend="mlflow", project="p"), tmp_path, "eval")
    assert isinstance(logger, MLFlowLogger)
    logger.log_scalar("robosuite/Lift/success", 0.5, step=3)
    database = (tmp_path / "logs" / "mlflow.db").resolve()
    assert ("tracking_uri", f"sqlite:///{database}") in fake_mlflow
    create = next(kw for name, kw, *_ in fake_mlflow if name == "create")
    assert create["name"] == "eval" and create["artifact_location"] == (tmp_path / "logs" / "mlflow").resolve().as_uri()
    assert ("metric", "robosuite/Lift/success", 0.5, 3) in fake_mlflow


@pytest.mark.parametrize("backend", ["mlflow", "wandb", "tensorboard"])
def test_a_backend_whose_package_is_missing_is_one_line_naming_pip_install(monkeypatch, backend):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == backend else real(name, *a))
    with pytest.raises(RecipeError) as err:
        check_logger(LoggerConfig(backend=backend), "lift.yaml")
    assert str(err.value) == (f"lift.yaml: logger.backend: {backend} needs the {backend} package, which is not "
                              f"installed here: pip install {backend} (or logger.backend=csv, or logger.backend= for "
                              "no logger)")
    with pytest.raises(RecipeError, match=f"pip install {backend}"):
        make_logger(LoggerConfig(backend=backend, project="p"), Path("/nonexistent"), "eval")


@pytest.mark.parametrize("backend", ["csv", "", None])
def test_csv_and_no_logger_need_nothing(backend):
    check_logger(LoggerConfig(backend=backend), "lift.yaml")
