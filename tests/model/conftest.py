import pytest
import torch

from model import build, get_config, random_batch


@pytest.fixture(scope="session")
def tiny_cfg():
    return get_config("tiny")


@pytest.fixture(scope="session")
def tiny_batch(tiny_cfg):
    return random_batch(tiny_cfg, 2, torch.Generator().manual_seed(0))


@pytest.fixture(scope="session")
def tiny_model():
    return build("tiny", seed=0)


@pytest.fixture(autouse=True)
def _one_thread():
    # Tiny tensors: one intra-op thread avoids oversubscription on a shared 2-core box.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
