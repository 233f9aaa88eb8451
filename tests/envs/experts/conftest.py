"""The envs the experts' tests share within a test module: a Lift and a FetchPickAndPlace, without cameras."""

import pytest

from worldagen_rl.envs import make_env


@pytest.fixture(scope="module")
def lift_env():
    env = make_env("robosuite/Lift", cameras=())
    yield env
    env.close()


@pytest.fixture(scope="module")
def fetch_env():
    env = make_env("gym/FetchPickAndPlace", cameras=())
    yield env
    env.close()
