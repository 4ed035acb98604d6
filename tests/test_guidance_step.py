import math

import pytest
import torch

from radp_guide import GuidanceStepConfig, Repel, Spheres, guidance_step


def _g(*rows):
    return torch.tensor(rows, dtype=torch.float64)


def test_polyak_and_literal_formulas():
    f = torch.tensor([2.0], dtype=torch.float64)
    g = _g([3.0, 4.0])  # ||g|| = 5
    pol = guidance_step(f, g, GuidanceStepConfig(eta=0.5, rule="polyak", max_norm=math.inf))
    torch.testing.assert_close(pol.delta, 0.5 * 2.0 / 25.0 * g)
    lit = guidance_step(f, g, GuidanceStepConfig(eta=0.5, rule="literal", max_norm=math.inf))
    torch.testing.assert_close(lit.delta, 0.5 / 25.0 * g)
    assert pol.applied.all() and (pol.reason == 0).all()


@pytest.mark.parametrize("rule", ["polyak", "literal"])
def test_constructed_gradients_zero_tiny_inf_nan_huge_mixed(rule):
    cfg = GuidanceStepConfig(eta=1.0, rule=rule, max_norm=0.5)
    f = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 0.0, float("nan"), 1.0], dtype=torch.float64)
    g = _g([0.0, 0.0], [1e-30, 0.0], [math.inf, 1.0], [math.nan, 1.0], [1e300, 1e300], [1.0, 0.0], [1.0, 0.0],
           [0.3, 0.4])
    res = guidance_step(f, g, cfg)
    assert torch.isfinite(res.delta).all()
    assert res.applied.tolist() == [False, False, False, False, True, False, False, True]
    assert res.reason.tolist() == [3, 3, 2, 2, 0, 1, 2, 0]
    assert (res.delta.norm(dim=1) <= 0.5 + 1e-12).all()
    # the huge but finite gradient keeps its direction
    assert res.delta[4, 0] > 0 and res.delta[4, 0] == res.delta[4, 1]


def test_per_element_normalisation_is_independent_across_the_batch():
    cfg = GuidanceStepConfig(eta=1.0, max_norm=math.inf)
    f = torch.tensor([1.0, 1.0], dtype=torch.float64)
    alone = guidance_step(f[:1], _g([1.0, 0.0]), cfg).delta
    together = guidance_step(f, _g([1.0, 0.0], [1e6, 0.0]), cfg).delta
    torch.testing.assert_close(together[:1], alone)


def test_literal_step_grows_without_bound_as_gradient_vanishes():
    cfg = GuidanceStepConfig(rule="literal", max_norm=math.inf)
    sizes = [float(guidance_step(torch.ones(1, dtype=torch.float64), _g([s]), cfg).delta.norm())
             for s in (1e-1, 1e-3, 1e-6)]
    assert sizes[0] < sizes[1] < sizes[2] and sizes[2] >= 1e6 - 1
    capped = guidance_step(torch.ones(1, dtype=torch.float64), _g([1e-6]), GuidanceStepConfig(rule="literal"))
    assert float(capped.delta.norm()) == pytest.approx(1.0)


def _polyak_size(form, distance):
    """Polyak step size for a point at `distance` m from a 5 cm sphere, with the gradient w.r.t. the point."""
    x = torch.tensor([[[distance, 0.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    term = Repel(Spheres(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0.05], dtype=torch.float64)),
                 form=form, margin=0.05)
    f = term(x)
    (g,) = torch.autograd.grad(f.sum(), x)
    return float(guidance_step(f.detach(), g, GuidanceStepConfig(max_norm=math.inf)).delta.norm())


def test_sigmoid_tail_keeps_a_polyak_step_of_constant_order_far_away():
    """The paper's sigmoid never reaches zero: ||g|| ~ 2 lam d f, so the Polyak step ~ 1/(2 lam d), not 0."""
    far = [_polyak_size("sigmoid", d) for d in (0.2, 0.3, 0.4)]
    for d, s in zip((0.2, 0.3, 0.4), far, strict=True):
        sig = 1 / (1 + math.exp(50.0 * (d**2 - 0.05**2)))
        assert s == pytest.approx(1.0 / ((1 - sig) * 2 * 50.0 * d), rel=1e-6)
    assert min(far) > 0.02  # 40 cm from the surface it still pushes 2.5 cm per tick


def test_compact_support_cost_gives_no_step_beyond_the_margin():
    assert _polyak_size("metric", 0.3) == 0.0
    assert _polyak_size("metric", 0.08) > 0.0  # inside the 5 cm margin of the surface
    f = torch.tensor([1e-9, 1e-3], dtype=torch.float64)
    res = guidance_step(f, _g([1.0], [1.0]), GuidanceStepConfig(min_cost=1e-6))
    assert res.applied.tolist() == [False, True]


def test_config_validation():
    for kw in ({"eta": -1.0}, {"eta": math.nan}, {"rule": "adam"}, {"max_norm": 0.0}, {"min_cost": -1.0}):
        with pytest.raises(ValueError):
            GuidanceStepConfig(**kw)
    with pytest.raises(ValueError, match=r"\(B,\)"):
        guidance_step(torch.ones(2, 1), torch.ones(2, 3), GuidanceStepConfig())
