import pytest
import torch

from radp_core.network import ConditionalUnet1D, UNetConfig


def _net(H=16):
    return ConditionalUnet1D(3, 6, 2, UNetConfig(down_dims=(16, 32, 64), n_groups=4, step_embed_dim=16, cond_dim=16))


def test_shapes_and_gradients():
    net = _net()
    x = torch.randn(4, 16, 3, requires_grad=True)
    out = net(x, torch.randint(0, 64, (4, 16)), torch.randn(4, 2, 6))
    assert out.shape == (4, 16, 3)
    out.sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_each_action_sees_its_own_noise_level():
    """Changing the level of one action changes the output; a shared-level net could not tell actions apart."""
    net = _net().eval()
    x, obs = torch.randn(1, 16, 3), torch.randn(1, 2, 6)
    k = torch.full((1, 16), 10)
    k2 = k.clone()
    k2[0, 5] = 60
    with torch.no_grad():
        a, b = net(x, k, obs), net(x, k2, obs)
    assert (a - b).abs().max() > 1e-4
    # permuting the per-action levels is not the same as shifting one global level
    k3 = torch.full((1, 16), 60)
    with torch.no_grad():
        assert (net(x, k3, obs) - b).abs().max() > 1e-4


def test_observation_conditions_output():
    net = _net().eval()
    x, k = torch.randn(1, 16, 3), torch.full((1, 16), 10)
    with torch.no_grad():
        assert (net(x, k, torch.zeros(1, 2, 6)) - net(x, k, torch.ones(1, 2, 6))).abs().max() > 1e-4


def test_config_validation():
    with pytest.raises(ValueError, match="n_groups"):
        UNetConfig(down_dims=(30, 60), n_groups=8)
    with pytest.raises(ValueError, match="kernel_size"):
        UNetConfig(kernel_size=4)
    with pytest.raises(ValueError, match="down_dims"):
        UNetConfig(down_dims=(-1,))
    with pytest.raises(ValueError, match="divisible"):
        UNetConfig(down_dims=(8, 16, 32), n_groups=4).check_horizon(6)
