"""The env registry: names, and the arguments make_env refuses before building anything."""

import pytest

from worldagen_rl.envs.registry import make_env


@pytest.mark.parametrize("size", [32.5, 32.0, 0, -8, "64", True])
def test_make_env_refuses_a_size_that_is_not_a_positive_integer(size):
    # 32.5 used to render 32 px images without a word
    with pytest.raises(ValueError, match=rf"make_env: size: expected a positive integer \(pixels\), got {size!r}"):
        make_env("robosuite/Lift", size=size)


@pytest.mark.parametrize("task", ["robosuite/Lift", "gym/FetchReach"])
def test_the_env_classes_refuse_a_fractional_size_themselves(task):
    from worldagen_rl.envs.registry import env_info

    with pytest.raises(ValueError, match="32.5"):
        env_info(task).factory(size=32.5)
