"""A training run for the two-writers test (tests/test_reliability2.py): exit 3 when the output is locked."""

import sys

import torch
from toy_point import collect_point_reach, point_reach_policy

from radp_core import SequenceDataset, TrainConfig, train
from radp_core.atomic import OutputLocked


def fit(out: str) -> None:
    torch.set_num_threads(1)
    obs, act, ends = collect_point_reach(10, seed=0)
    ds = SequenceDataset(obs, act, ends, 8, 2)
    try:
        train(point_reach_policy(), ds, TrainConfig(steps=60, batch_size=8, out_dir=out, progress=False,
                                                    checkpoint_every=20))
    except OutputLocked as e:
        print(e, file=sys.stderr)
        sys.exit(3)
