import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_policy

from radp_bench.data import collect_demos, load_demos
from radp_bench.envs import ReachObstacleEnv
from radp_bench.envs.reach_obstacle import expert_path
from radp_bench.evaluate import EvalConfig, RunConfig, check_policy_for_env, run_episodes, summarize, wilson
from radp_bench.guides import GuideSpec, SceneGuide
from radp_bench.methods import MethodConfig
from radp_bench.task import get_task
from radp_core import CandidatesConfig, Policy, SamplerConfig
from radp_guide import AvoidConfig, GuidanceStepConfig, RepelConfig, SmoothConfig

#: the four obstacle expressions: point repulsion alone, with the line of sight to the goal, along the path, with
#: the fan of swept segments
KINDS = {"point": AvoidConfig(sight=None), "point+sight": AvoidConfig(),
         "path": AvoidConfig(repel=RepelConfig(along="path"), sight=None),
         "point+swept": AvoidConfig(sight=None, fan=True)}


def spec(avoid: AvoidConfig | None = None, **kw) -> GuideSpec:
    """An unweighted Cartesian guide (``avoid``: default point+sight)."""
    return GuideSpec(avoid=avoid or AvoidConfig(), level_weight="none", **kw)

ROOT = Path(__file__).resolve().parents[1]


def test_collect_and_load_zarr(tmp_path):
    path = collect_demos(tmp_path / "d.zarr", n_episodes=3, episode_len=20, seed=5, progress=False)
    obs, act, ends = load_demos(path)
    assert obs.shape == (60, 6) and act.shape == (60, 3) and ends.tolist() == [20, 40, 60]
    # an absolute target at most one action step (1 cm per axis) away from the tcp
    assert np.abs(act - obs[:, :3]).max() <= 0.01 + 1e-6
    with pytest.raises(ValueError, match="does not exist"):
        load_demos(tmp_path / "missing.zarr")
    (tmp_path / "junk").mkdir()
    with pytest.raises(ValueError, match="not a radp demonstration dataset"):
        load_demos(tmp_path / "junk")


def test_cli_help():
    for args in ([], ["collect"], ["train"], ["eval"]):
        out = subprocess.run([sys.executable, "-m", "radp_bench.cli", *args, "--help"], capture_output=True, text=True)
        assert out.returncode == 0 and "usage" in out.stdout


@pytest.mark.parametrize("name", ["reach-v3-radp", "reach-v3-radp-x0", "reach-v3-dp"])
def test_shipped_checkpoints_load_and_fit_the_env(name):
    d = ROOT / "checkpoints" / name
    policy = Policy.from_pretrained(d)
    check_policy_for_env(policy, ReachObstacleEnv())
    assert policy.config.task == "reach-v3"
    assert sum(f.stat().st_size for f in d.iterdir()) < 20 * 2**20
    assert json.loads((d / "config.json").read_text())["policy"]["noise_levels"] == (
        "shared" if name.endswith("-dp") else "mixed")


def test_checkpoint_for_another_task_is_rejected():
    with pytest.raises(ValueError, match="obs_dim=4"):
        check_policy_for_env(tiny_policy(), ReachObstacleEnv())


class _Broken(torch.nn.Module):
    def forward(self, *a):
        raise RuntimeError("network exploded")


def test_evaluation_records_errors_and_continues():
    policy = tiny_policy(obs_dim=6, action_dim=3)
    policy.model = _Broken()
    rs = run_episodes("radp", policy, [0, 1], "static", MethodConfig(guide=spec()), RunConfig(batch=2))
    assert [r.failure for r in rs] == ["error: RuntimeError: network exploded"] * 2
    assert summarize(rs)["error_failures"] == 1.0


def test_expert_collides_in_static_episodes_and_metrics_are_consistent():
    rs = run_episodes("expert", None, [0, 1, 2], "static", run=RunConfig(batch=3))
    s = summarize(rs)
    assert s["collided_episodes"] == 1.0 and s["success"] == 0.0
    assert all(r.collision_steps > 0 and r.min_clearance < 0 and r.path_length > 0.1 for r in rs)
    # the whole-arm check (the robot's real geometry, fingers included) ran on every step: the fingers around the
    # tcp pass through the sphere too; arm collision steps and a zero clearance go together
    assert all(r.arm_collision_steps > 0 and r.min_arm_clearance == 0.0 for r in rs)
    assert all(r.strict_failure == "tcp collision" for r in rs)
    free = summarize(run_episodes("expert", None, [0, 1], "none", run=RunConfig(batch=2)))
    assert free["success"] == 1.0


def test_wilson_interval():
    lo, hi = wilson(90, 100)
    assert 0.82 < lo < 0.83 and 0.94 < hi < 0.95
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0


@pytest.mark.parametrize("kind", list(KINDS))
def test_obstacle_guides_charge_the_expert_path_and_not_a_free_one(kind):
    task = get_task("reach-v3")
    envs = [task.make_env("static") for _ in range(2)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, [0, 1], strict=True)])
    guide = SceneGuide(spec(KINDS[kind]), task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed)
    guide.update([e.scene() for e in envs], obs)
    # the expert's next 16 targets run into the sphere once they are within its margin
    paths = [expert_path(env.tcp, env.goal) for env in envs]
    i = [int(np.argmin(np.linalg.norm(p - env.obstacle_state().center, axis=1))) for p, env in zip(paths, envs,
                                                                                                    strict=True)]
    into = torch.tensor(np.stack([p[j - 8 : j + 8] for p, j in zip(paths, i, strict=True)]), dtype=torch.float32)
    cost = guide.term(into)
    assert cost.shape == (2,) and bool((cost > 0).all()) and bool(torch.isfinite(cost).all())
    far = into + torch.tensor([0.0, 0.0, 0.3])  # 30 cm above, and above the goal: nothing to avoid
    shift = {"point+sight": [0, 0, 0, 0, 0, 0.3], "path": [0, 0, 0.3, 0, 0, 0]}
    guide.update([e.scene() for e in envs], obs + np.array(shift.get(kind, [0.0] * 6)))
    assert float(guide.term(far).abs().max()) == 0.0
    with pytest.raises(ValueError, match="RepelConfig.along"):
        RepelConfig(along="magnet")
    with pytest.raises(ValueError, match="exactly one of avoid"):
        GuideSpec(avoid=None)


def test_guide_reads_radii_from_the_scene():
    task = get_task("reach-v3")
    envs = [task.make_env("static", obstacle_radius=r) for r in (0.03, 0.09)]
    obs = np.stack([env.reset(seed=0)[0] for env in envs])
    guide = SceneGuide(spec(KINDS["point"]), task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed)
    guide.update([e.scene() for e in envs], obs)
    (repel,) = guide.term.leaves()
    assert repel.spheres.radii[:, 0].tolist() == pytest.approx([0.03, 0.09])
    # a point 6 cm from the centre is clear of the 3 cm sphere's margin edge less than of the 9 cm one's inside
    c = torch.tensor(envs[0].scene().centers[0], dtype=torch.float32)
    p = (c + torch.tensor([0.06, 0.0, 0.0])).view(1, 1, 3).expand(2, 1, 3)
    cost = guide.term(p)
    assert 0 < float(cost[0]) < 1 < float(cost[1])


def test_smoothness_term_continues_the_measured_tcp_motion():
    task = get_task("reach-v3")
    envs = [task.make_env("none") for _ in range(2)]
    obs = np.stack([env.reset(seed=s)[0] for env, s in zip(envs, [0, 1], strict=True)])
    anchored = spec(AvoidConfig(sight=None, smooth=SmoothConfig(weight=2.0, accel=5.0, anchor=True)))
    guide = SceneGuide(anchored, task, [e.scene() for e in envs], envs[0].dt, envs[0].max_speed)
    smooth = next(t for t in guide.term.leaves() if t.name == "smooth")
    ee = torch.tensor(task.part(obs, "ee"), dtype=torch.float32)
    guide.update([e.scene() for e in envs], obs)  # first tick: at rest (previous = current)
    assert torch.equal(smooth.current, ee) and torch.equal(smooth.previous, ee)
    dt, v = envs[0].dt, torch.tensor([0.0, 0.2, 0.0])  # 0.2 m/s in +y
    steps = torch.arange(1, 17, dtype=torch.float32).view(1, -1, 1)
    obs2 = obs.copy()
    obs2[:, :3] += (v * dt).numpy()  # the tcp moved one step at v
    guide.update([e.scene() for e in envs], obs2)
    ee2 = torch.tensor(task.part(obs2, "ee"), dtype=torch.float32)
    assert torch.equal(smooth.previous, ee) and torch.equal(smooth.current, ee2)
    steady = ee2[:, None] + steps * v * dt  # the same velocity on: zero acceleration, free
    assert float(guide.term(steady).abs().max()) < 1e-6
    stop = ee2[:, None].expand(-1, 16, -1)  # stopping dead: 0.2 m/s in one step is 16 m/s^2 > 5
    zig = steady + torch.tensor([0.01, 0.0, 0.0]) * (-1) ** steps  # a 1 cm zig-zag
    assert float(guide.term(stop).min()) > 0 and float(guide.term(zig).min()) > float(guide.term(stop).max())
    free = SceneGuide(spec(AvoidConfig(sight=None, smooth=SmoothConfig(weight=2.0, accel=5.0))), task,
                      [e.scene() for e in envs], dt, 0.8)
    free.update([e.scene() for e in envs], obs2)  # nothing to anchor: stopping dead costs nothing, zig-zags do
    assert float(free.term(stop).abs().max()) == 0.0 and float(free.term(zig).min()) > 0
    off = SceneGuide(spec(KINDS["point"]), task, [e.scene() for e in envs], dt, 0.8)
    assert [t.name for t in off.term.leaves() if t.name == "smooth"] == []  # smooth=None: no term at all
    with pytest.raises(ValueError, match="SmoothConfig.weight"):
        SmoothConfig(weight=-1.0)
    with pytest.raises(ValueError, match="SmoothConfig.accel"):
        SmoothConfig(accel=0.0)
    with pytest.raises(ValueError, match="SmoothConfig.weight"):
        SmoothConfig(weight=float("nan"))
    rs = run_episodes("radp", tiny_policy(obs_dim=6, action_dim=3), [0], "static", MethodConfig(guide=anchored))
    assert not rs[0].failure.startswith("error") and rs[0].steps > 0  # through the sampler, every tick


def test_eval_config_validates_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="--obstacles"):
        EvalConfig(obstacles=("static", "dynamc"))
    with pytest.raises(ValueError, match="--episodes"):
        EvalConfig(episodes=0)
    for batch in (-1, 0):
        with pytest.raises(ValueError, match="RunConfig.batch"):
            RunConfig(batch=batch)
    with pytest.raises(ValueError, match="--out"):
        EvalConfig(out=tmp_path)
    with pytest.raises(ValueError, match="ArmConfig.margin"):
        AvoidConfig(arm=__import__("radp_guide").ArmConfig(margin=-0.01))
    with pytest.raises(ValueError, match="RepelConfig.margin"):
        RepelConfig(margin=0.0)
    with pytest.raises(ValueError, match="RepelConfig.margin must be a number"):
        RepelConfig(margin=True)
    with pytest.raises(ValueError, match="RepelConfig.margin must be a number"):
        RepelConfig(margin="0.05")
    from radp_bench.tuning import TuneConfig

    with pytest.raises(ValueError, match="--tune.obstacles"):
        EvalConfig(tune=TuneConfig(etas=(0.5,), val_episodes=10, obstacles=("scene", "wall")))
    with pytest.raises(ValueError, match="unknown task"):
        EvalConfig(task="no-such-task")
    with pytest.raises(ValueError, match="overlap the validation seeds"):
        EvalConfig(tune=TuneConfig(etas=(1.0,), val_episodes=100), seed=50)
    with pytest.raises(ValueError, match="does not exist"):
        EvalConfig(radp=MethodConfig(checkpoint=tmp_path / "nothing"))
    with pytest.raises(ValueError, match="need candidates > 1|CandidatesConfig.n"):
        CandidatesConfig(n=1, switch_margin=0.3)
    with pytest.raises(ValueError, match="resample"):
        CandidatesConfig(n=4, resample=0.5)
    assert CandidatesConfig(n=4, switch_margin=0.3, resample=2.0).resample == 2.0
    with pytest.raises(ValueError, match="iters must be an int >= 1"):
        SamplerConfig(step=GuidanceStepConfig(iters=0))
    with pytest.raises(ValueError, match="candidates, stall and compile are options of the RA-DP"):
        from radp_core import make_sampler

        make_sampler("dp", tiny_policy(), config=SamplerConfig(candidates=CandidatesConfig(n=3)))
    out = subprocess.run([sys.executable, "-m", "radp_bench.cli", "eval", "--obstacles", "static", "dynamc"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "--obstacles" in out.stderr


@pytest.mark.parametrize("argv,flag", [
    (["collect", "--n-episodes", "0"], "--n-episodes"),
    (["collect", "--task", "nope"], "--task"),
    (["train", "--data", "/no/such/dataset.zarr"], "--data"),
    (["train", "--data", ".", "--horizon", "12"], "--num-train-steps"),
    (["train", "--data", ".", "--steps", "0"], "--steps"),
    (["train", "--data", ".", "--resume", "--out", "/no/such/run"], "--resume"),
    (["train", "--data", ".", "--mix-ratio", "1.5"], "--mix-ratio"),
    (["train", "--data", ".", "--method", "dp", "--mix-ratio", "0.2"], "--mix-ratio"),
])
def test_collect_and_train_options_are_validated_before_any_work(argv, flag, tmp_path):
    from radp_bench.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code not in (0, None)


def test_train_mix_ratio_goes_into_the_policy_config():
    from radp_bench.cli import TrainArgs

    pc = TrainArgs(data=Path("."), mix_ratio=0.2).policy_config(6, 3, [-1.0] * 3, [1.0] * 3, "reach-v3")
    assert pc.mix_ratio == 0.2 and pc.noise_levels == "mixed"


def test_cli_turns_a_bad_dataset_into_an_error_message(tmp_path, capsys):
    from radp_bench.cli import main

    bad = tmp_path / "bad.zarr"
    bad.mkdir()
    (bad / "zarr.json").write_text("{}")
    with pytest.raises(SystemExit) as e:
        main(["train", "--data", str(bad), "--out", str(tmp_path / "run")])
    assert e.value.code == 1 and "not a radp demonstration dataset" in capsys.readouterr().err


def test_shipped_radp_avoids_a_static_obstacle_it_never_saw():
    """The shipped RA-DP checkpoint with the default guide: unguided it collides, guided it gets around."""
    policy = Policy.from_pretrained(ROOT / "checkpoints" / "reach-v3-radp")
    seeds = [30_000, 30_001, 30_002, 30_003]  # outside the tuning (0-99) and test (10000-10099) seeds
    run = RunConfig(batch=4, arm_check=False)
    unguided = summarize(run_episodes("radp-unguided", policy, seeds, "static", run=run))
    plain = MethodConfig(sampler=SamplerConfig(step=GuidanceStepConfig(eta=0.5)))  # point+sight, nothing else
    guided = summarize(run_episodes("radp", policy, seeds, "static", plain, run))
    assert unguided["collided_episodes"] == 1.0
    assert guided["success"] >= 0.75 and guided["mean_min_clearance_m"] > 0


class _CorruptAt:
    """A reach env whose observation turns bad (``value``) from step ``k`` on; everything else delegated."""

    def __init__(self, env, k: int, value: float):
        self.env, self.k, self.value, self.n = env, k, value, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, **kw):
        self.n = 0
        return self.env.reset(**kw)

    def step(self, action):
        o, r, term, trunc, info = self.env.step(action)
        self.n += 1
        if self.n >= self.k:
            o = o.copy()
            o[1] = self.value
        return o, r, term, trunc, info


@pytest.mark.parametrize("value", [float("nan"), 700.0])  # NaN, and millimetres where metres are expected
def test_one_bad_observation_ends_only_its_episode(value):
    """Screened by the controller (:meth:`ObservationHistory.bad`) before the batched call."""
    from radp_bench.rollout import SamplerController, rollout
    from radp_core import QueueSampler

    task = get_task("reach-v3")
    policy = tiny_policy(obs_dim=6, action_dim=3)

    def run(corrupt: bool):
        envs = [task.make_env("none", max_episode_steps=30) for _ in range(3)]
        if corrupt:
            envs[1] = _CorruptAt(envs[1], 5, value)
        sampler = QueueSampler(policy, seed=0)
        return rollout(task, envs, [0, 1, 2], SamplerController(sampler), arm_check=False)

    healthy, hit = run(False), run(True)
    assert hit[1].failure.startswith("error: ValueError: obs[1] rejected") and hit[1].steps == 5
    assert not hit[1].success and hit[1].strict_failure == hit[1].failure
    for i in (0, 2):  # the other episodes run to their end exactly as without the bad environment
        assert not hit[i].failure.startswith("error") and hit[i].steps == healthy[i].steps == 30
        assert hit[i].path_length == healthy[i].path_length and hit[i].jerk_mean == healthy[i].jerk_mean


def test_a_bad_observation_ends_only_its_episode_through_run_episodes_guided_and_delayed(monkeypatch):
    """The same through the evaluation's own controllers: guided (built after the reset) and under a latency."""
    policy = tiny_policy(obs_dim=6, action_dim=3)
    cls = type(get_task("reach-v3"))
    make = cls.make_env
    made = []

    def corrupt_second(self, *a, **kw):
        made.append(1)
        env = make(self, *a, **{**kw, "max_episode_steps": 20})
        return _CorruptAt(env, 4, float("inf")) if len(made) == 2 else env

    monkeypatch.setattr(cls, "make_env", corrupt_second)
    for latency in (None, 1):
        made.clear()
        rs = run_episodes("radp", policy, [0, 1, 2], "static", MethodConfig(guide=spec()),
                          RunConfig(batch=3, latency=latency))
        assert rs[1].failure.startswith("error: ValueError: obs[1] rejected"), (latency, rs[1].failure)
        assert [r.steps for r in rs] == [20, 4, 20] and not any(r.failure.startswith("error") for r in rs[::2])
