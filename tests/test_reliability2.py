"""Reliability, second round (issue #29): every option checked before work, one writer per output, nothing
unloadable written or loaded silently, bad data refused by the safety layer, the control loop's first read."""

import dataclasses
import json
import os
import socket
import subprocess
import sys
import typing
from enum import Enum
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tiny_policy
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file
from toy_point import collect_point_reach, point_reach_policy

from radp_bench import cli
from radp_bench.data import collect_demos, load_demos
from radp_bench.evaluate import EvalConfig, preset
from radp_core import Policy, QueueSampler, SequenceDataset, TrainConfig, train
from radp_core.atomic import OutputLocked, check_writable, locked
from radp_core.realtime import AsyncControlLoop, Chunker
from radp_guide import AvoidConfig, LinearizedArm, SafetyFilter, ShieldConfig, Spheres
from radp_guide._checks import check_fields

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_episodes(monkeypatch):
    """Fail the test if an evaluation gets as far as its episodes."""
    from radp_bench import evaluate

    def boom(*a, **k):
        raise AssertionError("an episode ran: the options were not checked first")

    monkeypatch.setattr(evaluate, "_run_eval", boom)
    monkeypatch.setattr(evaluate, "run_episodes", boom)


def _exit_code(argv, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    return e.value.code, capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- options, early


@pytest.mark.parametrize("case", ["parent-is-file", "read-only", "franka-avoid-guide", "franka-reach-checkpoint",
                                  "dp-candidates", "rtc-without-latency", "unknown-obstacle"])
def test_each_reported_case_exits_2_before_any_episode(case, tmp_path, capsys, monkeypatch, no_episodes):
    (tmp_path / "afile").write_text("x")
    out = ["--out", str(tmp_path / "r.json")]
    argv = {
        "parent-is-file": ["--out", str(tmp_path / "afile" / "r.json")],
        "read-only": ["--out", str(tmp_path / "ro" / "r.json")],
        "franka-reach-checkpoint": ["--task", "franka-reach", "--methods", "expert", "radp", "--radp.checkpoint",
                                    str(ROOT / "checkpoints/reach-v3-radp"), *out],
        "dp-candidates": ["--methods", "dp", "--dp.sampler.compile", "True", *out],
        "rtc-without-latency": ["--methods", "guided-dp-rtc", *out],
        "unknown-obstacle": ["--obstacles", "lava", *out],
    }.get(case)
    if case == "read-only":  # root ignores chmod: make the folder refuse new files as a read-only mount does
        (tmp_path / "ro").mkdir()
        import tempfile

        real = tempfile.mkstemp

        def mkstemp(*a, dir=None, **k):
            if dir is not None and Path(dir) == tmp_path / "ro":
                raise PermissionError(13, "Permission denied")
            return real(*a, dir=dir, **k)

        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    if case == "franka-avoid-guide":  # a Cartesian guide (with the safety filter) on the joint-space task
        cfg = tmp_path / "c.toml"
        cfg.write_text('task = "franka-reach"\nobstacles = ["static"]\n[radp.guide]\njoint = {}\n'
                       '[radp.guide.avoid.shield]\nmargin = 0.02\n')
        from radp_bench.evaluate import load_config

        with pytest.raises(ValueError, match="GuideSpec needs exactly one"):
            load_config(cfg)
        bad = preset("franka")
        bad = dataclasses.replace(bad, radp=dataclasses.replace(
            bad.radp, guide=dataclasses.replace(bad.radp.guide, joint=None, avoid=AvoidConfig(shield=ShieldConfig()))))
        with pytest.raises(ValueError, match="--methods radp .*Cartesian"):
            bad.check()
        return
    code, err = _exit_code(["eval", "--episodes", "2", *argv], capsys)
    assert code == 2 and "radp: error" in err or "error" in err.lower(), err[-400:]
    assert code == 2
    assert not (tmp_path / "r.json").exists()


def _leaves(tp, prefix=()):
    """(path, annotation) of every leaf option of a config dataclass, nested configs included."""
    hints = typing.get_type_hints(tp)
    for f in dataclasses.fields(tp):
        ann = hints[f.name]
        inner = [a for a in typing.get_args(ann) if dataclasses.is_dataclass(a)]
        if dataclasses.is_dataclass(ann) or inner:
            yield from _leaves(ann if dataclasses.is_dataclass(ann) else inner[0], (*prefix, f.name))
        else:
            yield (*prefix, f.name), ann


LEAVES = [(p, a) for p, a in _leaves(EvalConfig) if p[0] not in ("out", "resume")]


def _bad(ann):
    """A value of the wrong JSON type for ``ann``: always an error, whatever the option's range."""
    args = typing.get_args(ann)
    base = [a for a in args if a is not type(None)] or [ann]
    tp = base[0]
    if tp is bool:
        return 3
    if tp in (int, float):
        return "seven"
    if typing.get_origin(tp) is typing.Literal or (isinstance(tp, type) and issubclass(tp, Enum)):
        return "bogus"
    if typing.get_origin(tp) is tuple:
        return "not-a-list"
    return 5  # str, Path


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(leaf=st.sampled_from(LEAVES))
def test_every_documented_option_with_a_bad_value_exits_2_before_any_episode(leaf, tmp_path, capsys, no_episodes):
    path, ann = leaf
    doc: dict = {}
    node = doc
    for k in path[:-1]:
        node = node.setdefault(k, {})
    node[path[-1]] = _bad(ann)
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps(doc))
    code, err = _exit_code(["eval", "--config", str(cfg), "--out", str(tmp_path / "r.json")], capsys)
    assert code == 2, (path, err[-300:])
    assert path[-1] in err, (path, err[-300:])  # the option is named


@pytest.mark.parametrize("argv", [
    ["--episodes", "0"], ["--run.batch", "0"], ["--run.latency", "-1"], ["--radp.sampler.step.eta", "-1"],
    ["--radp.guide.avoid.repel.margin", "0"], ["--radp.sampler.max-action-change", "0"], ["--gif", "-1"],
    ["--radp.checkpoint", "/nonexistent"], ["--seed", "5", "tune:tune-config"], ["--threads", "-1"],
    ["--task", "nope"], ["--methods", "expert", "--obstacles", "none", "scene-v2", "lava"],
])
def test_documented_combinations_with_a_bad_value_exit_2(argv, tmp_path, capsys, no_episodes):
    code, err = _exit_code(["eval", *argv, "--out", str(tmp_path / "r.json")], capsys)
    assert code == 2, (argv, err[-300:])


CONFIGS = []
for mod in ("radp_core.schedule", "radp_core.training", "radp_core.samplers", "radp_core.policy", "radp_core.network",
            "radp_guide.recipe", "radp_guide.step", "radp_bench.envs.scenes", "radp_bench.methods",
            "radp_bench.tuning", "radp_bench.guides", "radp_bench.evaluate"):
    m = __import__(mod, fromlist=["x"])
    CONFIGS += [c for c in vars(m).values() if dataclasses.is_dataclass(c) and c.__module__ == mod
                and "__post_init__" in vars(c) and (c.__name__.endswith("Config") or c.__name__ == "GuideSpec")]


@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_every_config_field_refuses_a_value_of_the_wrong_type_naming_it(data):
    cls = data.draw(st.sampled_from(sorted(set(CONFIGS), key=lambda c: c.__name__)))
    field = data.draw(st.sampled_from([f for f in dataclasses.fields(cls) if f.init]))
    ann = typing.get_type_hints(cls)[field.name]
    bad = data.draw(st.sampled_from([v for v in (True, "0.05", object(), [1.0], float("nan"))
                                     if not _fits(v, ann)]))
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field.name}|{field.name}"):
        cls(**{field.name: bad})


def _fits(v, ann) -> bool:
    """Whether ``v`` is a legitimate value of ``ann`` (then it is no bad value)."""
    try:
        from radp_guide._checks import typed

        typed(v, ann, "x")
        return True
    except ValueError:
        return False


def test_check_fields_converts_and_the_configs_keep_their_types():
    @dataclasses.dataclass(frozen=True)
    class C:
        a: float = 1
        b: tuple[float, ...] = (1, 2)

        def __post_init__(self):
            check_fields(self)

    c = C()
    assert isinstance(c.a, float) and c.b == (1.0, 2.0) and all(isinstance(x, float) for x in c.b)
    with pytest.raises(ValueError, match="C.a must be a number"):
        C(a="0.05")
    with pytest.raises(ValueError, match="C.a must be a number"):
        C(a=True)


def test_check_writable_names_the_problem(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        check_writable(tmp_path / "f" / "x" / "y.json", "--out")
    assert check_writable(tmp_path / "new" / "deeper" / "y.json") == tmp_path / "new" / "deeper" / "y.json"
    assert not (tmp_path / "new").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["f"]


# ---------------------------------------------------------------------------------------------- resume


def _fit(out, steps, resume=False, policy=None, **kw):
    torch.manual_seed(0)
    obs, act, ends = collect_point_reach(10, seed=kw.pop("data_seed", 0))
    ds = SequenceDataset(obs, act, ends, 8, 2)
    cfg = TrainConfig(steps=steps, batch_size=8, out_dir=str(out), progress=False, resume=resume, **kw)
    return train(policy or point_reach_policy(), ds, cfg)


def test_resume_refuses_another_noise_schedule_network_or_dataset(tmp_path):
    _fit(tmp_path, 4, checkpoint_every=2)
    with pytest.raises(ValueError, match=r"schedule\.num_train_steps"):
        _fit(tmp_path, 8, resume=True, policy=point_reach_policy(K=16), checkpoint_every=2)
    with pytest.raises(ValueError, match="other data"):
        _fit(tmp_path, 8, resume=True, data_seed=1, checkpoint_every=2)
    _fit(tmp_path, 8, resume=True, checkpoint_every=2)  # the same settings resume


def test_resume_refuses_a_state_holding_nan_before_the_first_step(tmp_path):
    _fit(tmp_path, 4, checkpoint_every=2)
    state = tmp_path / "train_state" / "state.safetensors"
    from safetensors import safe_open

    with safe_open(str(state), "pt") as f:
        meta = f.metadata()
    t = load_file(str(state))
    k = next(k for k in t if k.startswith("model.") and t[k].is_floating_point())
    t[k] = t[k].clone()
    t[k].view(-1)[0] = float("nan")
    save_file(t, str(state), metadata=meta)
    rows = (tmp_path / "metrics.csv").read_text()
    with pytest.raises(ValueError, match="NaN or inf"):
        _fit(tmp_path, 8, resume=True, checkpoint_every=2)
    assert (tmp_path / "metrics.csv").read_text() == rows  # nothing trained, nothing logged


# ---------------------------------------------------------------------------------------------- one writer


def test_a_second_writer_is_refused_naming_the_first_and_a_stale_lock_is_taken(tmp_path):
    out = tmp_path / "run"
    with locked(out, "training output"):
        with pytest.raises(OutputLocked, match=rf"pid {os.getpid()} on {socket.gethostname()}"):
            _fit(out, 2)
    assert not (tmp_path / "run.lock").exists()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (tmp_path / "run.lock").write_text(json.dumps({"pid": int(dead.stdout), "host": socket.gethostname()}))
    _fit(out, 2)  # a killed writer's lock is stale: taken over
    assert (out / "policy").is_dir() and not (tmp_path / "run.lock").exists()
    (tmp_path / "run.lock").write_text(json.dumps({"pid": 1, "host": "another-host"}))
    with pytest.raises(OutputLocked, match="another-host"):
        _fit(out, 2)


def test_two_processes_training_into_one_folder_one_is_refused(tmp_path):
    code = ("import sys; sys.path.insert(0, {tests!r}); from reliability_worker import fit; "
            "fit({out!r})").format(tests=str(ROOT / "tests"), out=str(tmp_path / "run"))
    procs = [subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    codes = sorted(r for r, _ in results)
    assert codes == [0, 3], results  # one wrote, one was refused up front (exit 3: OutputLocked)
    Policy.from_pretrained(tmp_path / "run" / "policy")


def test_collect_and_eval_hold_a_lock_too(tmp_path, capsys):
    with locked(tmp_path / "d.zarr", "dataset"), pytest.raises(OutputLocked):
        collect_demos(tmp_path / "d.zarr", 1, 4, progress=False)
    with locked(tmp_path / "r.json", "--out"):
        code, err = _exit_code(["eval", "--methods", "expert", "--obstacles", "static", "--episodes", "1",
                                "--out", str(tmp_path / "r.json")], capsys)
    assert code != 0 and "being written by another radp process" in err


# ---------------------------------------------------------------------------------------------- checkpoints


def test_shipped_checkpoints_carry_the_digest_and_legacy_files_need_allow_legacy(tmp_path):
    from safetensors import safe_open

    for d in sorted((ROOT / "checkpoints").iterdir()):
        with safe_open(str(d / "model.safetensors"), "pt") as f:
            assert "config_sha256" in (f.metadata() or {}), d
        Policy.from_pretrained(d)
    p = tiny_policy()
    p.save_pretrained(tmp_path / "p")
    w = tmp_path / "p" / "model.safetensors"
    save_file(load_file(str(w)), str(w), metadata={"format": "radp-policy"})  # as an older radp wrote it
    with pytest.raises(ValueError, match="no config digest.*allow_legacy=True"):
        Policy.from_pretrained(tmp_path / "p")
    with pytest.warns(UserWarning, match="no config digest"):
        Policy.from_pretrained(tmp_path / "p", allow_legacy=True)


def test_a_missing_device_is_named_not_called_a_corrupt_file(tmp_path):
    p = tiny_policy()
    p.save_pretrained(tmp_path / "p")
    for dev in ("cuda:99", "nonsense"):
        with pytest.raises(ValueError, match=f"map_location='{dev}'") as e:
            Policy.from_pretrained(tmp_path / "p", map_location=dev)
        assert "corrupt" not in str(e.value)


def test_an_interrupted_swap_is_recovered_on_load_and_before_the_next_write(tmp_path):
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True).stdout)
    d = tmp_path / "d.zarr"
    collect_demos(d, 2, 4, progress=False)
    before = load_demos(d)
    d.rename(tmp_path / f"d.zarr.old-{dead}")  # killed between the two renames of the next collect
    for a, b in zip(load_demos(d), before, strict=True):  # the load renames it back
        np.testing.assert_array_equal(a, b)
    d.rename(tmp_path / f"d.zarr.old-{dead}")
    with pytest.raises(ValueError, match="exists; pass overwrite=True"):  # the next collect sees it, not a void
        collect_demos(d, 2, 4, progress=False)
    assert d.is_dir() and not list(tmp_path.glob("d.zarr.old-*"))
    p = tiny_policy()
    p.save_pretrained(tmp_path / "p")
    (tmp_path / "p").rename(tmp_path / f"p.old-{dead}")
    Policy.from_pretrained(tmp_path / "p")
    assert (tmp_path / "p").is_dir()


# ---------------------------------------------------------------------------------------------- safety layer


def _filter(B=2, **kw):
    sph = Spheres(torch.tensor([[0.3, 0.0, 0.0]]), torch.tensor([0.05]), dt=0.0125)
    return SafetyFilter(sph, current=torch.zeros(B, 3), max_step=0.01, **kw)


def test_the_safety_filter_refuses_bad_commands_and_mismatched_data():
    f = _filter()
    for bad in (float("nan"), float("inf")):
        cmd = torch.zeros(2, 3)
        cmd[1, 0] = bad
        with pytest.raises(ValueError, match=r"command \(B, 3\) m contains NaN or inf in rows \[1\]"):
            f(cmd)
    with pytest.raises(ValueError, match="current holds 2 end-effectors.*B=3"):
        f(torch.zeros(3, 3))
    sph = Spheres(torch.zeros(4, 1, 3) + 0.3, torch.full((4, 1), 0.05), dt=0.0125)
    g = SafetyFilter(sph, current=torch.zeros(3))
    with pytest.raises(ValueError, match="spheres hold 4 environments.*B=2"):
        g(torch.zeros(2, 3))
    arm = LinearizedArm(torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), torch.zeros(3), [0.05, 0.04])
    arm.gains = torch.full((2, 3, 3), float("nan"))  # what a broken linearisation would hold
    h = SafetyFilter(sph.__class__(torch.tensor([[0.3, 0, 0]]), torch.tensor([0.05])), bodies=[arm],
                     current=torch.zeros(3))
    with pytest.raises(ValueError, match=r"bodies\[0\] returned NaN"):
        h(torch.zeros(1, 3) + 0.01)


def test_the_linearised_arm_refuses_millimetres_and_mismatched_batches():
    with pytest.raises(ValueError, match="arm_radii .* metres \\(were millimetres passed\\?\\)"):
        LinearizedArm(torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), torch.zeros(3), [50.0, 40.0])
    with pytest.raises(ValueError, match="same batch"):
        LinearizedArm(torch.zeros(2, 2, 3), torch.eye(3).expand(2, 2, 3, 3), torch.zeros(3, 3), [0.05, 0.04])
    arm = LinearizedArm(torch.zeros(4, 2, 3), torch.eye(3).expand(4, 2, 3, 3), torch.zeros(4, 3), [0.05, 0.04])
    with pytest.raises(ValueError, match="4 environments, traj has B=2"):
        arm(torch.zeros(2, 5, 3))


# ---------------------------------------------------------------------------------------------- the loop


LO, HI = np.array([-0.5, -0.5]), np.array([0.5, 0.5])


def _loop_policy():
    p = tiny_policy(horizon=8, action_low=tuple(LO), action_high=tuple(HI))
    p.obs_normalizer.fit(torch.rand(100, 4) * 2 - 1)
    p.action_normalizer.fit(torch.rand(100, 2) * 2 - 1)
    return p


@pytest.mark.parametrize("first", ["raises", "nan", "shape"])
def test_the_first_read_fails_as_a_runtime_error(first):
    def get_obs():
        if first == "raises":
            raise OSError("sensor offline")
        return np.full(4, np.nan) if first == "nan" else np.zeros((2, 2, 4))

    sent = []
    loop = AsyncControlLoop(Chunker(QueueSampler(_loop_policy(), seed=0), "queue"), get_obs, sent.append, LO, HI,
                            period=0.005, delay=1)
    with pytest.raises(RuntimeError, match="could not start"):
        loop.run(5)
    assert sent == []  # nothing was ever sent, so nothing is held


def test_faults_within_max_faults_are_ridden_out_and_counted_one_more_stops():
    p = _loop_policy()
    calls = {"n": 0}

    class Flaky(QueueSampler):
        def step_chunk(self, *a, **k):
            calls["n"] += 1
            if calls["n"] % 4 == 0:
                raise RuntimeError("injected")
            return super().step_chunk(*a, **k)

    reads = {"n": 0}

    def get_obs():
        reads["n"] += 1
        if reads["n"] % 7 == 0:
            return np.full(4, np.nan)
        return np.full(4, 0.01)

    sent = []
    loop = AsyncControlLoop(Chunker(Flaky(p, seed=0), "queue"), get_obs, sent.append, LO, HI, period=0.004, delay=1,
                            max_faults=1)
    st = loop.run(80)
    assert st.ticks == 80 == len(sent) and st.invalid == 0
    assert st.policy_errors >= 3 and st.read_errors >= 8
    assert np.isfinite(np.stack(sent)).all()
    dying = {"n": 0}

    def dying_obs():  # three good reads, then the sensor is gone
        dying["n"] += 1
        if dying["n"] > 3:
            raise OSError("sensor gone")
        return np.zeros(4)

    loop = AsyncControlLoop(Chunker(QueueSampler(p, seed=0), "queue"), dying_obs, sent.append, LO, HI, period=0.004,
                            delay=1, max_faults=2)
    with pytest.raises(RuntimeError, match="control loop stopped.*sensor gone"):
        loop.run(80)
    assert loop.stats.read_errors == 3  # two ridden out, the third stops the loop
