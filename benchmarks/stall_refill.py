"""An experiment that was not adopted (docs/notebook.md, "Two more tries at the static stall"): RA-DP refills a
stalled queue by a guided denoising from fresh noise, the replan Guided-DP makes, on static-v2.

    MUJOCO_GL=osmesa python benchmarks/stall_refill.py --seeds 0 50 [--window 40 --disp 0.02 --cost 1.0]

A stall: an environment's executed commands moved less than ``--disp`` m over ``--window`` ticks while the guide
still charged more than ``--cost``; its queue row is then refilled as ``QueueSampler.reset`` fills it, with the
guide applied at each denoising step. The sampler is a subclass swapped into ``make_sampler`` for this run only.
Prints strict success, missed goals, the path against the expert's and the refills.
"""

import argparse
import json

import numpy as np
import torch

import radp_core.samplers as S
from radp_core.queue import QueueSampler

ap = argparse.ArgumentParser()
ap.add_argument("--seeds", type=int, nargs=2, default=[0, 150])
ap.add_argument("--window", type=int, default=40)
ap.add_argument("--disp", type=float, default=0.02)
ap.add_argument("--cost", type=float, default=1.0)
ap.add_argument("--latency", type=int, default=None)
ap.add_argument("--realtime", action="store_true")
ap.add_argument("--out", default=None)
a = ap.parse_args()
torch.set_num_threads(1)
REFILLS = [0]

class StallQueue(QueueSampler):
    def reset(self, obs, stride=None):
        super().reset(obs, stride)
        self._acts, self._since = [], None

    def refill(self, mask):
        B, H, D = self.queue.shape
        gap = self.stride * self.tau
        s = self.stride
        noise = self.policy.noise
        x = self._noise(B, H, D)
        queue = torch.empty(B, H, D)
        queue[:, H - s:] = x[:, H - s:]
        for j in range(H // s, 1, -1):
            k = torch.full((B, H), j * gap, dtype=torch.long)
            c0, c1 = noise.ddim_coefficients(k, k - gap, x)
            x = self.denoiser.step(x, k, self.history.value, c0, c1, self.guidance).x_prev
            queue[:, (j - 2) * s:(j - 1) * s] = x[:, (j - 2) * s:(j - 1) * s]
        self.queue = torch.where(mask.view(-1, 1, 1), queue, self.queue)
        REFILLS[0] += int(mask.sum())

    def step_chunk(self, obs, offset=0):
        out = super().step_chunk(obs, offset)
        cost = self.stats.last_cost
        self._acts.append(out[:, 0].clone())
        W = a.window
        if len(self._acts) > W:
            self._acts.pop(0)
            B = out.shape[0]
            if self._since is None:
                self._since = torch.full((B,), W)
            self._since += 1
            disp = (self._acts[-1] - self._acts[0]).norm(dim=-1)
            stalled = (disp < a.disp) & (self._since > W)
            if cost is not None and cost.shape == (B,):
                stalled &= cost > a.cost
            if bool(stalled.any()) and self.guidance is not None:
                with torch.no_grad():
                    self.refill(stalled)
                self._since[stalled] = 0
        return out

S.QueueSampler = StallQueue
from radp_bench.methods import RunConfig, run_episodes, shipped_checkpoint  # noqa: E402
from radp_bench.presets import radp_scene, radp_scene_realtime  # noqa: E402
from radp_core import Policy  # noqa: E402

policy = Policy.from_pretrained(shipped_checkpoint("reach-v3", "radp"))
setting = radp_scene_realtime() if a.realtime else radp_scene()
seeds = list(range(*a.seeds))
rs = run_episodes("radp", policy, seeds, "static-v2", setting, RunConfig(batch=50, latency=a.latency))
ok = np.mean([r.strict_success for r in rs])
missed = np.mean([r.strict_failure == "goal missed" for r in rs])
arm = np.mean([r.strict_failure == "arm collision" for r in rs])
tcp = np.mean([r.strict_failure == "tcp collision" for r in rs])
path = np.mean([r.path_length for r in rs]) / np.mean([r.reference_path_length for r in rs])
print(f"strict {ok:.3f} missed {missed:.3f} arm {arm:.3f} tcp {tcp:.3f} path {path:.2f}x refills {REFILLS[0]}", vars(a))
print("failed", [r.seed for r in rs if not r.strict_success])
if a.out:
    json.dump({"args": vars(a), "strict": ok, "missed": missed, "path": path, "refills": REFILLS[0],
               "failed": [r.seed for r in rs if not r.strict_success]}, open(a.out, "w"))
