import pytest
import torch
from _models_util import small_config

from worldagen_rl.models import WorldAgen


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(1)
    yield


@pytest.fixture
def model():
    torch.manual_seed(0)
    return WorldAgen(small_config()).eval()
