import torch

from radp_core.normalizer import MinMaxNormalizer


def test_maps_data_range_to_unit_interval_and_round_trips():
    data = torch.randn(100, 3) * torch.tensor([1.0, 10.0, 0.1]) + 5
    n = MinMaxNormalizer(3).fit(data)
    y = n.normalize(data)
    torch.testing.assert_close(y.min(0).values, -torch.ones(3))
    torch.testing.assert_close(y.max(0).values, torch.ones(3))
    torch.testing.assert_close(n.unnormalize(y), data, atol=1e-5, rtol=1e-5)


def test_constant_dimension_maps_to_zero_without_division_by_zero():
    data = torch.stack([torch.linspace(0, 1, 10), torch.full((10,), 0.25)], dim=1)
    n = MinMaxNormalizer(2).fit(data)
    y = n.normalize(data)
    assert torch.isfinite(y).all()
    assert (y[:, 1] == 0).all()
    torch.testing.assert_close(n.unnormalize(y), data)
    # a normalised value of 0.5 in a constant dim still maps to finite data near the constant
    assert torch.isfinite(n.unnormalize(torch.tensor([[0.0, 0.5]]))).all()
