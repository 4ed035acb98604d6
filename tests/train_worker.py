"""Launched by test_crash_resume.py: trains the point-reach policy a few steps (``RADP_FAULT`` may kill it)."""

import sys

import torch
from toy_point import collect_point_reach, point_reach_policy

from radp_core.training import SequenceDataset, TrainConfig, train

torch.set_num_threads(1)
out, steps, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "resume"
torch.manual_seed(0)
obs, act, ends = collect_point_reach(20, seed=0)
ds = SequenceDataset(obs, act, ends, 8, 2)
train(point_reach_policy(), ds, TrainConfig(steps=steps, batch_size=16, out_dir=out, progress=False, resume=resume,
                                            log_every=2, checkpoint_every=4))
