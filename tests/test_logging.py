"""`radp train --log tensorboard|wandb` (issue #32): the metrics rows reach the logger, csv stays the record."""

import csv

import pytest
import torch
from toy_point import collect_point_reach, point_reach_policy

from radp_core.training import SequenceDataset, TrainConfig, train


def _fit(out, steps, log, resume=False):
    torch.manual_seed(0)
    obs, act, ends = collect_point_reach(10, seed=0)
    cfg = TrainConfig(steps=steps, batch_size=8, out_dir=str(out), progress=False, log_every=2, checkpoint_every=4,
                      log=log, resume=resume)
    return train(point_reach_policy(), SequenceDataset(obs, act, ends, 8, 2), cfg)


def _csv_losses(out):
    with open(out / "metrics.csv") as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f)}


def test_tensorboard_gets_the_csv_rows_and_a_resume_replaces_the_tail(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "tb"
    _fit(out, 4, "tensorboard")
    _fit(out, 8, "tensorboard", resume=True)
    acc = EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    events = acc.Scalars("train/loss")
    got = {e.step: e.value for e in events}
    assert sorted(got) == [2, 4, 6, 8] and len(events) == 4  # each step once, across the resume
    want = _csv_losses(out)
    assert got == pytest.approx(want, rel=1e-5)
    assert [e.step for e in acc.Scalars("train/lr")] == [2, 4, 6, 8]


def test_wandb_offline_run_records_the_rows_and_a_resume_continues_the_run(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    out = tmp_path / "wb"
    _fit(out, 4, "wandb")
    run_id = (out / "wandb_run_id").read_text().strip()
    _fit(out, 8, "wandb", resume=True)
    assert (out / "wandb_run_id").read_text().strip() == run_id  # the same wandb run, resumed
    runs = sorted((out / "wandb").glob(f"offline-run-*-{run_id}"))
    assert runs, "no offline wandb run was written"
    logged = b"".join(f.read_bytes() for r in runs for f in r.glob("*.wandb"))
    # the run's records (protobuf) hold the metric names and the config we sent
    assert b"train/loss" in logged and b"train/lr" in logged and b"noise_levels" in logged


def test_unknown_or_missing_logger_is_refused(monkeypatch):
    with pytest.raises(ValueError, match="log must be one of"):
        TrainConfig(log="mlflow")
    import importlib.util
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "wandb" else real(n, *a))
    with pytest.raises(ValueError, match=r"needs the 'wandb' package.*radp\[wandb\]"):
        TrainConfig(log="wandb")
