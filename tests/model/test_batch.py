import pytest
import torch

from base.errors import UserError
from model import batch_spec, random_batch, validate_batch
from model.batch import encode_instruction


def test_random_batch_matches_spec(tiny_cfg):
    b = random_batch(tiny_cfg, 3, torch.Generator().manual_seed(1))
    assert validate_batch(b, tiny_cfg) == 3
    for key, (shape, dtype) in batch_spec(tiny_cfg).shapes().items():
        assert b[key].dtype == dtype and tuple(b[key].shape) == (3, *shape)
    # physically sensible: the future path moves forward, 4 s at >= 5 m/s
    assert (b["target"][:, -1, 0] > 15).all()
    assert torch.equal(b["ego_status"][:, 4:].sum(1), torch.ones(3))


def test_random_batch_is_deterministic(tiny_cfg):
    a = random_batch(tiny_cfg, 2, torch.Generator().manual_seed(7))
    b = random_batch(tiny_cfg, 2, torch.Generator().manual_seed(7))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_instruction_bytes():
    x = encode_instruction("turn left", 64)
    assert x.dtype == torch.uint8 and x.shape == (64,)
    assert bytes(x[:9].tolist()) == b"turn left" and int(x[9:].sum()) == 0


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda b: b.pop("images"), "missing key 'images'"),
        (lambda b: b.__setitem__("speed", torch.zeros(2)), "unknown key 'speed'"),
        (lambda b: b.__setitem__("images", b["images"].float()), "dtype"),
        (lambda b: b.__setitem__("target", torch.zeros(2, 7, 3)), "shape"),
        (lambda b: b.__setitem__("ego_status", torch.full((2, 8), float("nan"))), "non-finite"),
        (lambda b: b.__setitem__("ego_history", torch.zeros(3, 4, 3)), "batch size"),
    ],
)
def test_bad_batches_are_one_line_user_errors(tiny_cfg, mutate, message):
    b = random_batch(tiny_cfg, 2, torch.Generator().manual_seed(0))
    mutate(b)
    with pytest.raises(UserError, match=message) as e:
        validate_batch(b, tiny_cfg)
    assert "\n" not in str(e.value)


def test_target_optional_for_inference(tiny_cfg):
    b = random_batch(tiny_cfg, 2, with_target=False)
    assert validate_batch(b, tiny_cfg, need_target=False) == 2
    with pytest.raises(UserError, match="target"):
        validate_batch(b, tiny_cfg)
