import glob
import os
import warnings

import pytest
import torch

if glob.glob("/usr/lib/*/libOSMesa.so.8"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")  # offscreen rendering on a CPU (make test installs libosmesa6)
torch.set_num_threads(1)  # tiny test networks: threads only contend on the 2-core CI machine
warnings.filterwarnings("ignore", message=".*passive.*")


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def tiny_policy(noise_levels="mixed", prediction="sample", horizon=8, K=32, obs_dim=4, action_dim=2, **kw):
    from radp_core import Policy, PolicyConfig, ScheduleConfig, UNetConfig

    pc = PolicyConfig(obs_dim=obs_dim, action_dim=action_dim, horizon=horizon, n_obs_steps=2,
                      noise_levels=noise_levels, prediction=prediction, **kw)
    return Policy(pc, UNetConfig(down_dims=(16, 32), n_groups=4, step_embed_dim=16, cond_dim=16, kernel_size=3),
                  ScheduleConfig(num_train_steps=K))


class IdentityDenoiser(torch.nn.Module):
    """x0 = x: a denoiser whose Jacobian is the identity, so guidance effects are easy to predict."""

    def forward(self, x, levels, obs):
        return x * 1.0
