import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from toy_point import collect_point_reach, point_reach_policy

from radp_core import Policy
from radp_core.training import SequenceDataset, TrainConfig, sample_levels, train


def test_sample_levels_modes():
    g = torch.Generator().manual_seed(0)
    shared = sample_levels(64, 8, 32, "shared", 0.6, g)
    assert (shared == shared[:, :1]).all() and shared.min() >= 1 and shared.max() <= 32
    stair = sample_levels(16, 8, 32, "mixed", 0.0, g)
    assert (stair == 4 * torch.arange(1, 9)).all()
    mixed = sample_levels(2000, 8, 32, "mixed", 0.6, g)
    frac_indep = (mixed != 4 * torch.arange(1, 9)).any(1).float().mean()
    assert 0.55 < frac_indep < 0.65 and mixed.min() >= 1 and mixed.max() <= 32
    with pytest.raises(ValueError, match="multiple"):
        sample_levels(2, 5, 32, "mixed", 0.5, g)


def test_dataset_windows_pad_within_episodes():
    obs = np.arange(10, dtype=np.float32).reshape(10, 1).repeat(2, 1)
    act = obs[:, :1] * 10
    ds = SequenceDataset(obs, act, [4, 10], horizon=3, n_obs_steps=2)
    o, a = ds.batch(torch.tensor([0, 3, 4]))
    assert o[:, :, 0].tolist() == [[0, 0], [2, 3], [4, 4]]  # history padded with the episode's first obs
    assert a[:, :, 0].tolist() == [[0, 10, 20], [30, 30, 30], [40, 50, 60]]  # actions padded with the last
    with pytest.raises(ValueError, match="episode_ends"):
        SequenceDataset(obs, act, [4, 9], 3, 2)
    bad = obs.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        SequenceDataset(bad, act, [4, 10], 3, 2)


def _fit(out, steps, resume=False, **kw):
    torch.manual_seed(0)
    obs, act, ends = collect_point_reach(20, seed=0)
    policy = point_reach_policy()
    ds = SequenceDataset(obs, act, ends, 8, 2)
    cfg = TrainConfig(steps=steps, batch_size=16, out_dir=str(out), progress=False, resume=resume, **kw)
    return train(policy, ds, cfg)


def test_resume_continues_exactly_and_writes_artifacts(tmp_path):
    straight = _fit(tmp_path / "a", 12, checkpoint_every=6)
    _fit(tmp_path / "b", 6, checkpoint_every=6)
    resumed = _fit(tmp_path / "b", 12, resume=True, checkpoint_every=6)
    for (k, v), (_, w) in zip(straight.state_dict().items(), resumed.state_dict().items(), strict=True):
        torch.testing.assert_close(v, w, msg=k)
    rows = (tmp_path / "a" / "metrics.csv").read_text().strip().splitlines()
    assert rows[0] == "step,loss,lr,seconds" and len(rows) >= 2
    loaded = Policy.from_pretrained(tmp_path / "a" / "policy")
    key = "model.final.1.weight"
    torch.testing.assert_close(loaded.state_dict()[key], straight.state_dict()[key])


def test_training_reduces_the_loss(tmp_path):
    _fit(tmp_path / "c", 60, log_every=10, checkpoint_every=0)
    losses = [float(r.split(",")[1]) for r in (tmp_path / "c" / "metrics.csv").read_text().splitlines()[1:]]
    assert losses[-1] < 0.5 * losses[0]


def test_config_validation():
    for kw in ({"steps": 0}, {"lr": -1.0}, {"ema_decay": 1.0}, {"device": "tpu"}, {"warmup_steps": -1}):
        with pytest.raises(ValueError):
            TrainConfig(**kw)
    obs, act, ends = collect_point_reach(2, seed=0)
    with pytest.raises(ValueError, match="obs_dim"):
        train(point_reach_policy(), SequenceDataset(obs[:, :3], act, ends, 8, 2), TrainConfig(steps=1))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_cpu_processes_hold_identical_weights(tmp_path):
    worker = Path(__file__).with_name("ddp_worker.py")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(worker), str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    w0, w1 = load_file(str(tmp_path / "rank0.safetensors")), load_file(str(tmp_path / "rank1.safetensors"))
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    # and the weights moved away from the initialisation
    init = point_reach_policy().state_dict()
    assert any(not torch.equal(init[k], w0[k]) for k in w0 if k.startswith("model."))


def test_snapshots_are_exported_every_n_steps_and_load(tmp_path):
    final = _fit(tmp_path / "s", 12, checkpoint_every=0, snapshot_every=4)
    snaps = sorted(p.name for p in (tmp_path / "s" / "snapshots").iterdir())
    assert snaps == ["step_000004", "step_000008", "step_000012"]
    last = Policy.from_pretrained(tmp_path / "s" / "snapshots" / "step_000012")
    key = "model.final.1.weight"
    torch.testing.assert_close(last.state_dict()[key], final.state_dict()[key])
    with pytest.raises(ValueError, match="snapshot_every"):
        TrainConfig(snapshot_every=-1)
