import pytest
import torch
from diffusers import DDIMScheduler

from radp_core.schedule import NoiseSchedule, ScheduleConfig


def _diffusers(K, clip):
    return DDIMScheduler(num_train_timesteps=K, beta_schedule="squaredcos_cap_v2", prediction_type="sample",
                         clip_sample=clip, set_alpha_to_one=True, steps_offset=0, timestep_spacing="leading")


def test_alpha_bar_matches_diffusers():
    K = 64
    ours = NoiseSchedule(ScheduleConfig(num_train_steps=K))
    ref = _diffusers(K, False).alphas_cumprod.double()  # diffusers keeps float32 tables
    assert ours.alpha_bar[0] == 1.0
    torch.testing.assert_close(ours.alpha_bar[1:], ref, atol=1e-6, rtol=0)


@pytest.mark.parametrize("clip", [False, True])
@pytest.mark.parametrize("K,H", [(64, 16), (100, 10), (32, 8)])
def test_uniform_ddim_matches_diffusers_float64(K, H, clip):
    ref = _diffusers(K, clip)
    ref.alphas_cumprod = ref.alphas_cumprod.double()
    ours = NoiseSchedule(ScheduleConfig(num_train_steps=K, clip_sample=clip))
    ours.alpha_bar = torch.cat([torch.ones(1, dtype=torch.float64), ref.alphas_cumprod])  # same table: test the step
    ref.set_timesteps(H)
    tau = K // H
    g = torch.Generator().manual_seed(1)
    B, D = 3, 4
    x = torch.randn(B, H, D, generator=g, dtype=torch.float64)
    y = x.clone()
    for t in ref.timesteps:
        x0 = 1.5 * torch.randn(B, H, D, generator=g, dtype=torch.float64)  # outside [-1, 1] to exercise clipping
        # our step re-derives eps from the clipped x0 (diffusers: use_clipped_model_output=True)
        x = ref.step(x0, int(t), x, use_clipped_model_output=clip).prev_sample
        level = torch.full((B, H), int(t) + 1)  # diffusers timestep t == our level t + 1
        y = ours.ddim_step(y, x0, level, level - tau)
        torch.testing.assert_close(y, x, atol=1e-6, rtol=0)


def test_add_noise_matches_diffusers():
    K = 64
    ref = _diffusers(K, False)
    ours = NoiseSchedule(ScheduleConfig(num_train_steps=K))
    x0, eps = torch.randn(2, 16, 3), torch.randn(2, 16, 3)
    t = torch.tensor([5, 40])
    expected = ref.add_noise(x0, eps, t)
    got = ours.add_noise(x0, (t + 1).unsqueeze(1).expand(2, 16), eps)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


def test_per_element_step_equals_per_level_steps():
    ours = NoiseSchedule(ScheduleConfig(num_train_steps=64, clip_sample=False))
    B, H, D = 2, 16, 3
    k = 4 * torch.arange(1, H + 1).expand(B, H)
    x, x0 = torch.randn(B, H, D, dtype=torch.float64), torch.randn(B, H, D, dtype=torch.float64)
    got = ours.ddim_step(x, x0, k, k - 4)
    for h in range(H):
        kk = torch.full((B, H), int(k[0, h]))
        ref = ours.ddim_step(x, x0, kk, kk - 4)
        torch.testing.assert_close(got[:, h], ref[:, h])
    # level tau -> 0 returns exactly the clean prediction; a clean action stays clean
    torch.testing.assert_close(got[:, 0], x0[:, 0])
    zero = torch.zeros(B, H, dtype=torch.long)
    torch.testing.assert_close(ours.ddim_step(x, x0, zero, zero - 4), x0)


def test_add_noise_level_zero_is_clean_and_level_k_is_mostly_noise():
    ours = NoiseSchedule(ScheduleConfig(num_train_steps=64))
    x0, eps = torch.randn(1, 2, 3), torch.randn(1, 2, 3)
    out = ours.add_noise(x0, torch.tensor([[0, 64]]), eps)
    torch.testing.assert_close(out[:, 0], x0[:, 0])
    assert (out[:, 1] - eps[:, 1]).abs().max() < 1e-2


def test_config_validation():
    with pytest.raises(ValueError, match="multiple of the horizon"):
        ScheduleConfig(num_train_steps=100).check_horizon(16)
    with pytest.raises(ValueError, match="num_train_steps"):
        ScheduleConfig(num_train_steps=0)
    with pytest.raises(ValueError, match="beta_schedule"):
        ScheduleConfig(beta_schedule="nope")
    with pytest.raises(ValueError, match="integer tensor"):
        NoiseSchedule(ScheduleConfig()).add_noise(torch.zeros(1, 2, 1), torch.zeros(1, 2), torch.zeros(1, 2, 1))
    assert ScheduleConfig(num_train_steps=64).check_horizon(16) == 4


def test_signal_rate_is_sqrt_alpha_bar_of_each_level():
    s = NoiseSchedule(ScheduleConfig(num_train_steps=16))
    k = torch.tensor([[0, 1, 8, 16]])
    w = s.signal_rate(k)
    assert w.shape == (1, 4) and w.dtype == torch.get_default_dtype()
    assert torch.allclose(w.double(), s.alpha_bar[k].sqrt(), atol=1e-7) and float(w[0, 0]) == 1.0
    assert bool((w[0, 1:] < w[0, :-1]).all())  # less signal at every higher level
    with pytest.raises(ValueError, match="integer tensor"):
        s.signal_rate(torch.tensor([0.5]))
