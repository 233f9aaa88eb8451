"""The toy env for Ray's worker processes, and a worker that dies once where a test arms it.

Not a test module: ``tests/acting/test_ray_backend.py`` and ``tests/app/test_study_ray.py`` start a local
Ray cluster whose workers import it (``PYTHONPATH``) and run :func:`register` as their setup hook, so that
``toy/Reach`` exists in every worker as it does in the test's process.

A worker playing the episode of seed :data:`CRASH_SEED` dies (``os._exit``, as a segfault in the simulator
would) at its step 2 when the file ``$WORLDAGEN_RAY_TEST_DIR/armed`` exists; the first to rename it away
dies, so the episode's retry plays on.
"""

import dataclasses
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
TESTS = HERE.parent
for path in (TESTS / "app", TESTS / "train", TESTS / "data"):
    if str(path) not in sys.path:
        sys.path.insert(0, str(path))

from _study_kill import toy_info  # noqa: E402
from _toy_env import ToyReachEnv  # noqa: E402

#: the episode whose worker is killed at its step 2 once the test arms it
CRASH_SEED = 100_003
#: the folder of the ``armed`` file (set in the workers' environment by the test)
DIR_VAR = "WORLDAGEN_RAY_TEST_DIR"


def _claim_crash() -> bool:
    folder = os.environ.get(DIR_VAR)
    if not folder:
        return False
    try:
        os.rename(Path(folder) / "armed", Path(folder) / f"fired-{os.getpid()}")
    except FileNotFoundError:
        return False
    return True


class CrashOnceEnv(ToyReachEnv):
    def _step(self, tensordict):
        if self.seed_now == CRASH_SEED and self.t == 2 and _claim_crash():
            os._exit(3)
        return super()._step(tensordict)


def crash_once_factory(*, size=16, cameras=None, seed=None, shift=None, terminate_on_success=True, **kwargs):
    env = CrashOnceEnv(size=size, horizon=40, terminate_on_success=terminate_on_success)
    if seed is not None:
        env.set_seed(seed)
    return env


def toy_entry():
    """``toy/Reach`` whose worker dies once, where armed (else the plain toy env)."""
    return dataclasses.replace(toy_info(), factory=crash_once_factory)


def register() -> None:
    """Ray's ``worker_process_setup_hook``: the toy env in this worker's registry."""
    from worldagen_rl.envs import registry

    registry._REGISTRY["toy/Reach"] = toy_entry()


def ray_init(tmp: Path, num_cpus: int = 2, address: "str | None" = None):
    """A local Ray cluster of ``num_cpus`` CPUs (or the one at ``address``) whose workers have the toy env;
    ``tmp`` is the arming folder."""
    import ray

    # the checkout under test first (the workers' setup hook imports the package before Ray adds the driver's paths)
    path = os.pathsep.join([str(TESTS.parent), str(HERE), *filter(None, [os.environ.get("PYTHONPATH")])])
    ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path, DIR_VAR: str(tmp), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")},
                          "worker_process_setup_hook": "_ray_toy.register"})
    return ray


#: why the Ray tests skip where the extra is missing
NO_RAY = "the ray extra is not installed (pip install -e '.[ray]')"


def cluster(tmp_path_factory):
    """A real local Ray cluster of 2 CPUs whose workers have the toy env; yields its arming folder.

    Each test module makes it its fixture: ``cluster = pytest.fixture(scope="module")(_ray_toy.cluster)``.
    """
    import pytest

    ray = pytest.importorskip("ray", reason=NO_RAY)
    tmp = tmp_path_factory.mktemp("ray")
    ray_init(tmp)
    yield tmp
    ray.shutdown()


def trained_run(tmp_path_factory, overrides: list[str]):
    """A tiny policy trained on the toy env's demos (the recipe of ``overrides`` in a fresh run folder); yields
    the recipe. The toy env is registered here for its lifetime.

    Each test module makes it its fixture, with its own overrides (see tests/acting/test_ray_backend.py).
    """
    from worldagen_rl.data.collect import collect_demos
    from worldagen_rl.envs import registry
    from worldagen_rl.recipe import load_recipe
    from worldagen_rl.train.pretrain import pretrain

    registry._REGISTRY["toy/Reach"] = toy_entry()
    run = tmp_path_factory.mktemp("run")
    cfg = load_recipe(None, [f"out_dir={run}", f"data.store={run}/demos", *overrides])
    collect_demos("toy/Reach", cfg.data.store, cfg.data.episodes, seed=cfg.data.seed, size=cfg.env.size,
                  max_steps=cfg.env.horizon, action_noise=cfg.data.action_noise,
                  stop_after_success=cfg.data.stop_after_success, progress=False)
    pretrain(cfg, progress=False)
    yield cfg
    registry._REGISTRY.pop("toy/Reach", None)
