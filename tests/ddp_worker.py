"""Launched by test_training.py under torch.distributed.run: trains a few steps, saves this rank's weights."""

import sys

import torch
from safetensors.torch import save_file
from toy_point import collect_point_reach, point_reach_policy

from radp_core.training import SequenceDataset, TrainConfig, train

torch.set_num_threads(1)
out = sys.argv[1]
obs, act, ends = collect_point_reach(20, seed=0)
policy = point_reach_policy()
ds = SequenceDataset(obs, act, ends, 8, 2)
policy = train(policy, ds, TrainConfig(steps=4, batch_size=8, out_dir=out, progress=False, checkpoint_every=0))
rank = torch.distributed.get_rank()
save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, f"{out}/rank{rank}.safetensors")
torch.distributed.destroy_process_group()
