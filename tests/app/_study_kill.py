"""Run ``worldagen study STUDY.yaml`` on the toy env and SIGKILL this very process at a chosen point.

Not a test module: ``tests/app/test_study.py`` starts it as ``python _study_kill.py POINT STEP STUDY.yaml``.
The points are ``_pretrain_kill.py``'s (inside the cell's pretraining) and ``in_eval``: when the cell's
first evaluation starts, its pretraining having returned (``STEP`` unused).
"""

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "train"), str(HERE.parent / "data")]

from _pretrain_kill import die, install  # noqa: E402
from _toy_env import INSTRUCTION, ToyReachEnv  # noqa: E402


def toy_factory(*, size=16, cameras=None, seed=None, shift=None, terminate_on_success=True, **kwargs):
    env = ToyReachEnv(size=size, horizon=40, terminate_on_success=terminate_on_success)
    if seed is not None:
        env.set_seed(seed)
    return env


def toy_info():
    """The registry entry of ``toy/Reach`` (the real envs are loaded first, so that loading them later does not clash)."""
    from worldagen_rl.envs import registry

    registry._load_all()
    return registry.EnvInfo(name="toy/Reach", factory=toy_factory, cameras=("image", "wrist_image"),
                            default_cameras=("image", "wrist_image"), action_dim=7, state_dim=7,
                            instruction=INSTRUCTION, horizon=40)


if __name__ == "__main__":
    point, step, study = sys.argv[1:]
    from worldagen_rl.envs import registry
    from worldagen_rl.app import study as study_mod

    registry._REGISTRY["toy/Reach"] = toy_info()
    if point == "in_eval":
        study_mod.run_eval = lambda *args, **kwargs: die()
    else:
        install(point, int(step))
    from worldagen_rl.cli import main

    sys.exit(main(["study", study]))
