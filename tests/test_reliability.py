"""The reliability guarantees of docs/reliability.md, one test per class of failure (issue #9's examples).

Crash-and-resume of training is in test_crash_resume.py, fuzzing of the loaders in test_fuzz.py.
"""

import json
import os
import stat
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
import toy_point  # noqa: F401 - registers the point-reach task
from conftest import tiny_policy

from radp_bench.data import collect_demos, load_demos
from radp_bench.envs import ReachObstacleEnv
from radp_core import Policy, QueueSampler
from radp_core.atomic import replace_dir, write_text
from radp_core.history import ObservationLimits
from radp_core.training import SequenceDataset, TrainConfig, train
from radp_guide import Repel, RepelSwept, SpeedLimit, Spheres, Waypoint, WorkspaceBox
from radp_guide.kinematics import JointCollision


def _collect(path, **kw):
    return collect_demos(path, n_episodes=2, episode_len=6, progress=False, task="point-reach", **kw)


# ---------------------------------------------------------------------- data never lost or corrupted
def test_collect_never_replaces_other_files_and_asks_before_replacing_a_dataset(tmp_path):
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="folder of other files"):
        _collect(other)
    with pytest.raises(ValueError, match="folder of other files"):
        _collect(other, overwrite=True)
    assert (other / "notes.txt").read_text() == "keep me"
    d = _collect(tmp_path / "d.zarr", seed=0)
    first = load_demos(d)[0].copy()
    with pytest.raises(ValueError, match="overwrite"):
        _collect(d, seed=1)
    np.testing.assert_array_equal(load_demos(d)[0], first)
    _collect(d, seed=1, overwrite=True)
    assert not np.array_equal(load_demos(d)[0], first)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.zarr", "mine"]  # nothing left beside


def test_dataset_with_a_missing_chunk_is_rejected(tmp_path):
    d = _collect(tmp_path / "d.zarr")
    chunks = [p for p in (d / "data" / "obs").rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert chunks, "no chunk files found"
    chunks[0].unlink()
    with pytest.raises(ValueError, match="sha256"):
        load_demos(d)


def test_failed_save_leaves_the_old_checkpoint_and_permissions_are_kept(tmp_path, monkeypatch):
    import radp_core.policy as policy_module

    p = tiny_policy()
    d = p.save_pretrained(tmp_path / "ckpt")
    os.chmod(d / "config.json", 0o640)
    before = {f.name: f.read_bytes() for f in d.iterdir()}
    q = tiny_policy(prediction="epsilon")

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(policy_module, "save_file", disk_full)
    with pytest.raises(OSError):
        q.save_pretrained(d)
    assert {f.name: f.read_bytes() for f in d.iterdir()} == before
    assert Policy.from_pretrained(d).config.prediction == "sample"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["ckpt"]
    monkeypatch.undo()
    q.save_pretrained(d)
    assert stat.S_IMODE((d / "config.json").stat().st_mode) == 0o640  # kept
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE((d / "model.safetensors").stat().st_mode) == 0o666 & ~umask  # like open(), not mkstemp's 0600
    assert Policy.from_pretrained(d).config.prediction == "epsilon"


def test_save_pretrained_never_replaces_a_folder_of_other_files(tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="holds other files"):
        tiny_policy().save_pretrained(tmp_path / "mine")
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_a_hybrid_of_two_checkpoints_does_not_load(tmp_path):
    a = tiny_policy().save_pretrained(tmp_path / "a")
    b = tiny_policy(prediction="epsilon").save_pretrained(tmp_path / "b")
    (a / "config.json").write_bytes((b / "config.json").read_bytes())  # new config, old weights
    with pytest.raises(ValueError, match="config digest mismatch"):
        Policy.from_pretrained(a)


def test_write_text_keeps_mode_and_replace_dir_is_all_or_nothing(tmp_path):
    f = tmp_path / "x.json"
    f.write_text("old")
    os.chmod(f, 0o604)
    write_text(f, "new")
    assert f.read_text() == "new" and stat.S_IMODE(f.stat().st_mode) == 0o604
    d = tmp_path / "folder"
    d.mkdir()
    (d / "a").write_text("1")
    with pytest.raises(RuntimeError), replace_dir(d) as tmp:
        (tmp / "a").write_text("2")
        raise RuntimeError("crash while writing")
    assert (d / "a").read_text() == "1" and sorted(x.name for x in tmp_path.iterdir()) == ["folder", "x.json"]


def test_corrupt_or_mismatched_training_state_gives_a_clear_error(tmp_path):
    obs, act, ends = toy_point.collect_point_reach(4, seed=0)
    ds = SequenceDataset(obs, act, ends, 8, 2)

    def fit(steps, **kw):
        torch.manual_seed(0)
        cfg = TrainConfig(steps=steps, batch_size=8, out_dir=str(tmp_path), progress=False, checkpoint_every=0, **kw)
        return train(toy_point.point_reach_policy(), ds, cfg)

    fit(2)
    with pytest.raises(ValueError, match="lr=0.001"):
        fit(4, resume=True, lr=0.01)  # other settings than the run being resumed
    state = tmp_path / "train_state" / "state.safetensors"
    state.write_bytes(state.read_bytes()[:1000])
    with pytest.raises(ValueError, match="state.safetensors"):
        fit(4, resume=True)
    (tmp_path / "metrics.csv").write_text("")  # an empty metrics file gets its header back
    state.unlink()
    fit(2, resume=True)
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0] == "step,loss,lr,seconds"


# ---------------------------------------------------------------------- the config schema
@pytest.mark.parametrize("section,key,value,match", [
    ("policy", "prediction", None, "missing key"),
    ("schedule", "clip_sample", "false", "must be true or false"),
    ("policy", "horizon", 8.0, "must be an integer"),
    ("policy", "horizon", True, "must be an integer"),
    ("unet", "down_dims", "16,32", "must be an array"),
    ("schedule", "beta_end", "0.02", "must be a number"),
    ("policy", "mix_ratio", 2.0, "mix_ratio must be a probability"),
    ("policy", "extra", 1, "unknown key"),
])
def test_config_schema_names_the_file_and_the_key(tmp_path, section, key, value, match):
    d = tiny_policy().save_pretrained(tmp_path / "ckpt")
    cfg = json.loads((d / "config.json").read_text())
    if value is None:
        del cfg[section][key]
    else:
        cfg[section][key] = value
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=match) as e:
        Policy.from_pretrained(d)
    assert "config.json" in str(e.value) and repr(section) in str(e.value)
    assert key in str(e.value) or "mix_ratio" in str(e.value)


# ---------------------------------------------------------------------- guidance terms
def _sph(m=1):
    return Spheres(torch.zeros(m, 3), torch.full((m,), 0.05))


@pytest.mark.parametrize("make", [
    lambda v: Repel(_sph(), margin=v), lambda v: Repel(_sph(), omega=v), lambda v: RepelSwept(_sph(), margin=v),
    lambda v: _joint(margin=v),
    lambda v: _joint(omega=v), lambda v: SpeedLimit(v_max=v, dt=0.1), lambda v: SpeedLimit(v_max=1.0, dt=v),
    lambda v: Waypoint(torch.zeros(1, 3), scale=v), lambda v: WorkspaceBox(torch.zeros(3), torch.ones(3), scale=v),
])
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1.0, 0.0, "0.5", True])
def test_every_term_rejects_the_same_bad_parameter_the_same_way(make, bad):
    with pytest.raises(ValueError, match="must be a (finite )?number"):
        make(bad)


def _joint(**kw):
    class FakeFK:  # the parameter checks come before any kinematics are built
        in_dim = 7
    return JointCollision(_sph(), fk=FakeFK(), **kw)


def test_terms_with_data_for_another_batch_name_the_term():
    traj = torch.zeros(1, 4, 3)
    with pytest.raises(ValueError, match="waypoint.*expected \\(B, H\\)"):
        Waypoint(torch.zeros(3, 2, 3))(traj)  # points for 3 environments, a batch of 1
    with pytest.raises(ValueError, match="speed_limit"):
        SpeedLimit(v_max=1.0, dt=0.1, current=torch.zeros(3, 3))(torch.zeros(2, 4, 3))
    with pytest.raises(ValueError, match="repel: obstacles are given for 3 environments"):
        (Repel(Spheres(torch.zeros(3, 1, 3), torch.full((3, 1), 0.05))) + Waypoint(torch.zeros(1, 3)))(
            torch.zeros(2, 4, 3))


def test_update_changes_counts_in_one_call_and_is_all_or_nothing():
    sph = _sph(1)
    guide = Repel(sph) + RepelSwept(sph, anchor=torch.zeros(3)) + Waypoint(torch.zeros(1, 3))
    traj = torch.full((1, 4, 3), 0.5)
    guide.update(centers=torch.zeros(2, 3), radii=torch.tensor([0.05, 0.1]))  # a second obstacle appears
    assert sph.centers.shape == (2, 3) and guide(traj).shape == (1,)
    guide.update(centers=torch.zeros(4, 3, 3), radii=torch.full((4, 3), 0.05), points=torch.zeros(4, 2, 3))
    assert guide(torch.zeros(4, 4, 3)).shape == (4,)  # now 4 environments, 3 spheres each, 2 waypoints
    before = (sph.centers.clone(), sph.radii.clone(), guide.terms[2].points.clone())
    with pytest.raises(ValueError, match="radii"):
        guide.update(points=torch.ones(4, 2, 3), centers=torch.ones(4, 3, 3), radii=torch.full((4, 3), -1.0))
    torch.testing.assert_close(sph.centers, before[0])
    torch.testing.assert_close(sph.radii, before[1])
    torch.testing.assert_close(guide.terms[2].points, before[2])  # the waypoint, set first, was restored too
    with pytest.raises(ValueError, match="no term has slot"):
        guide.update(centres=torch.zeros(1, 3))


# ---------------------------------------------------------------------- observations and the control loop
def _sampler():
    p = tiny_policy(obs_dim=4, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    p.obs_normalizer.fit(torch.rand(100, 4))  # training range [0, 1] per feature
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    return QueueSampler(p, seed=0)


def test_observations_far_outside_the_training_range_are_errors_and_near_ones_warnings():
    s = _sampler()
    with pytest.raises(ValueError, match="training range.*millimetres"):
        s.reset(torch.full((1, 4), 500.0))  # metres given as millimetres
    with pytest.raises(ValueError, match="training range"):
        s.reset(torch.full((1, 4), 1e30))
    s.reset(torch.full((1, 4), 0.5))
    with pytest.warns(RuntimeWarning, match="obs_out_of_range"):
        a = s.step(torch.tensor([[0.5, 0.5, 0.5, 1.6]]))  # 2.2 in normalised units: beyond the warning limit
    assert s.stats.obs_out_of_range == 1 and torch.isfinite(a).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s.step(torch.tensor([[0.5, 0.5, 0.5, 1.6]]))  # warned once per sampler, still counted
    assert s.stats.obs_out_of_range == 2
    loose = QueueSampler(s.policy, obs_limits=ObservationLimits(warn=1e3, error=1e4))
    with pytest.warns(RuntimeWarning):  # beyond warn, within error: a warning, not an error
        loose.reset(torch.full((1, 4), 1500.0))
    with pytest.raises(ValueError, match="warn <= error"):
        ObservationLimits(warn=2.0, error=1.0)


def test_a_feature_that_barely_moved_in_training_is_judged_on_a_floored_range():
    p = tiny_policy(obs_dim=4, action_low=(-1.0, -1.0), action_high=(1.0, 1.0))
    data = torch.rand(100, 4)
    data[:, 3] = 0.9966 + 0.0034 * torch.rand(100)  # a gripper that stayed open: range [0.9966, 1]
    p.obs_normalizer.fit(data)
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    s = QueueSampler(p, seed=0)
    s.reset(torch.tensor([[0.5, 0.5, 0.5, 0.998]]))
    with pytest.warns(RuntimeWarning, match="obs_out_of_range"):  # -10.6 normalised: a warning, not an error
        a = s.step(torch.tensor([[0.5, 0.5, 0.5, 0.98]]))
    assert torch.isfinite(a).all() and s.stats.obs_out_of_range > 0
    with pytest.raises(ValueError, match=r"obs\[0, 3\].*half-ranges.*millimetres"):
        s.step(torch.tensor([[0.5, 0.5, 0.5, 980.0]]))  # a unit error on that feature is still caught
    strict = QueueSampler(p, seed=0, obs_limits=ObservationLimits(floor=0.0, min_half_range=0.0))  # raw range
    with pytest.raises(ValueError, match="training range"):
        strict.reset(torch.tensor([[0.5, 0.5, 0.5, 0.98]]))
    with pytest.raises(ValueError, match="floor"):
        ObservationLimits(floor=-0.1)
    with pytest.raises(ValueError, match="min_half_range"):
        ObservationLimits(min_half_range=float("nan"))


def test_env_needs_reset_and_pays_the_success_reward_once():
    env = ReachObstacleEnv("none")
    with pytest.raises(gym.error.ResetNeeded, match="before the first step"):
        env.step(np.zeros(3))
    env.reset(seed=0)
    goal = env.goal
    rewards, term = [], False
    for _ in range(200):
        _, r, term, trunc, _ = env.step(goal)
        rewards.append(r)
        if term or trunc:
            break
    assert term and rewards[-1] == 1.0 and sum(rewards) == 1.0
    with pytest.raises(gym.error.ResetNeeded, match="episode is over"):
        env.step(goal)
    holding = ReachObstacleEnv("none", terminate_on_success=False)  # the demonstrations' mode
    holding.reset(seed=0)
    out = [holding.step(goal) for _ in range(80)]
    assert not any(o[2] for o in out) and out[-1][1] == 1.0


def test_history_bad_flags_exactly_the_rows_a_step_rejects():
    s = _sampler()
    s.reset(torch.full((4, 4), 0.5))
    rows = torch.tensor([[0.5, 0.5, 0.5, 0.5], [0.5, float("nan"), 0.5, 0.5], [0.5, 0.5, 500.0, 0.5],
                         [0.5, 0.5, 0.5, 1.6]])  # fine, NaN, millimetres, beyond warn only
    assert s.history.bad(rows).tolist() == [False, True, True, False]
    for row in rows:  # agrees with what a step raises on, row by row
        one = _sampler()
        one.reset(torch.full((1, 4), 0.5))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if s.history.bad(row[None])[0]:
                with pytest.raises(ValueError):
                    one.step(row[None])
            else:
                one.step(row[None])
    with pytest.raises(ValueError, match=r"shape \(B, obs_dim=4\)"):
        s.history.bad(torch.zeros(4, 3))
