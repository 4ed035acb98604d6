"""The easy path: nested configs that round-trip, presets, the library recipe, a public scene, an eval that can be
interrupted and resumed."""

import json
import os
import signal
import subprocess
import sys
from dataclasses import fields, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from radp_bench.evaluate import EvalConfig, config_json, load_config, preset, task_default
from radp_bench.methods import RunConfig, run_episodes, shipped_checkpoint
from radp_bench.presets import PRESETS, guided_dp_scene, radp_scene
from radp_bench.tuning import TuneConfig, tuning_grid
from radp_core import CandidatesConfig, Policy, StallConfig
from radp_guide import ArmConfig, AvoidConfig, RepelConfig, SceneAvoidance, ShieldConfig, SphereScene

ROOT = Path(__file__).resolve().parents[1]


def _roundtrip(cfg: EvalConfig, tmp_path: Path) -> EvalConfig:
    p = tmp_path / "cfg.json"
    p.write_text(json.dumps(config_json(cfg)))
    return load_config(p)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_round_trips_through_its_json(name, tmp_path):
    cfg = preset(name)
    assert _roundtrip(cfg, tmp_path) == cfg
    tuned = replace(cfg, tune=TuneConfig(etas=(0.5, 1.0), obstacles=cfg.obstacles[:1]),
                    run=RunConfig(latency="measured"),
                    radp=replace(cfg.radp, sampler=replace(cfg.radp.sampler, candidates=CandidatesConfig(n=3))))
    assert _roundtrip(tuned, tmp_path) == tuned


def test_a_partial_toml_overrides_only_what_it_names(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text('episodes = 3\n[radp.guide.avoid.repel]\nmargin = 0.07\n[dp.guide.avoid]\narm = false\n')
    with pytest.raises(ValueError, match="arm"):  # a component is an object or null, not a bool
        load_config(p)
    p.write_text('episodes = 3\n[radp.guide.avoid.repel]\nmargin = 0.07\n[radp.guide.avoid.smooth]\nweight = 2.0\n')
    cfg = load_config(p)
    assert cfg.episodes == 3 and cfg.radp.guide.avoid.repel == RepelConfig(margin=0.07, lane=0.3)
    assert cfg.radp.guide.avoid.smooth.weight == 2.0 and cfg.radp.guide.avoid.smooth.accel == 5.0  # class defaults
    assert cfg.radp.guide.avoid.arm == radp_scene().guide.avoid.arm and cfg.dp == guided_dp_scene()
    p.write_text("[radp.guide.avoid.repel]\nmargine = 0.07\n")
    with pytest.raises(ValueError, match="unknown key.*margine"):
        load_config(p)
    p.write_text("[radp.guide.avoid.repel]\nmargin = -0.07\n")
    with pytest.raises(ValueError, match="RepelConfig.margin"):
        load_config(p)


def test_the_defaults_are_the_published_setting_of_each_method():
    cfg = EvalConfig()
    assert cfg.radp == radp_scene() and cfg.dp == guided_dp_scene() and cfg.obstacles == ("scene-v2",)
    r, g = cfg.radp, cfg.dp
    assert (r.guide.avoid.repel.lane, g.guide.avoid.repel.lane) == (0.3, 0.6)  # each method's own lane and step
    assert (r.sampler.step.eta, r.sampler.step.max_norm, r.sampler.max_action_change) == (0.25, 0.3, 0.02)
    assert r.sampler.stall == StallConfig() and g.sampler.stall is None
    assert (g.sampler.step.eta, g.sampler.step.max_norm, g.sampler.max_action_change) == (0.5, 1.0, None)
    assert len(fields(EvalConfig)) <= 15
    rt = preset("scene-v2-realtime")  # the real-time setting: the headline's with four options changed
    assert rt.radp.guide == r.guide and rt.dp == g and rt.obstacles == ("scene-v2", "moving-v2")
    assert rt.radp.sampler == replace(r.sampler, gradient="x0", compile="auto", stall=None)
    assert rt.radp.realtime.predict_state
    franka = preset("franka")
    assert franka.task == "franka-reach" and franka.radp.guide.avoid is None and franka.radp.guide.joint.lead == 8


def test_tuning_varies_only_the_step_and_form_and_keeps_every_other_option():
    """The old grid rebuilt its guide field by field and dropped --repel-margin; this one replaces fields."""
    base = radp_scene()
    avoid = replace(base.guide.avoid, repel=replace(base.guide.avoid.repel, margin=0.07))
    setting = replace(base, guide=replace(base.guide, avoid=avoid))
    grid = tuning_grid(setting, TuneConfig(etas=(0.1, 0.5), forms=("metric", "sigmoid")))
    assert [lbl for lbl, _ in grid] == [{"form": f, "eta": e} for f in ("metric", "sigmoid") for e in (0.1, 0.5)]
    for label, s in grid:
        assert s.guide.avoid.repel.margin == 0.07 and s.guide.avoid.repel.form == label["form"]
        assert s.sampler.step.eta == label["eta"] and s.sampler.step.max_norm == 0.3
        assert s.guide.avoid.arm == setting.guide.avoid.arm and s.guide.avoid.shield == setting.guide.avoid.shield
        assert replace(s, guide=setting.guide, sampler=setting.sampler) == setting


def test_cli_preset_flags_override_and_bad_values_exit_2_before_any_episode(tmp_path):
    import tyro

    from radp_bench import cli

    base, rest = cli._eval_defaults(["--preset", "scene-v2", "--radp.guide.avoid.repel.lane", "0.4"])
    cfg = tyro.cli(EvalConfig, args=rest, default=base, config=(tyro.conf.CascadeSubcommandArgs,))
    assert cfg.radp.guide.avoid.repel.lane == 0.4 and cfg.radp.guide.avoid.arm.lane == 0.3
    base, rest = cli._eval_defaults(["--task", "franka-reach"])
    assert tyro.cli(EvalConfig, args=rest, default=base).radp == preset("franka").radp
    for argv in (["--preset", "nope"], ["--radp.guide.avoid.repel.margin", "0"], ["--run.batch", "0"],
                 ["--methods", "dp", "--dp.sampler.compile", "True"],
                 ["--task", "franka-reach", "--preset", "scene-v2"], ["--out", str(tmp_path)]):
        out = subprocess.run([sys.executable, "-m", "radp_bench.cli", "eval", *argv], capture_output=True, text=True,
                             timeout=120)
        assert out.returncode == 2 and "error" in out.stderr, (argv, out.stderr[-500:])


def test_gymnasium_make_works_after_importing_the_package_and_takes_a_public_scene():
    out = subprocess.run([sys.executable, "-c", "import radp_bench, gymnasium as g; "
                          "print(type(g.make('radp/ReachObstacle-v0').unwrapped).__name__)"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ReachObstacleEnv", out.stderr[-500:]
    env = gym.make("radp/ReachObstacle-v0", obstacle="static").unwrapped
    obs, info = env.reset(seed=3)
    mine = SphereScene(obs[None, :3] + [[0.15, 0.0, 0.0]], [0.04], [[-0.1, 0.0, 0.0]])  # 15 cm to the side
    obs2, info = env.reset(seed=3, options={"scene": mine})
    assert np.array_equal(obs, obs2) and np.allclose(env.scene().centers, mine.centers)  # same start, my sphere
    assert info["arm_clearance"] > 0 and not info["arm_collision"]
    env.set_scene(SphereScene(obs[None, :3], [0.05]))  # on the tcp: the arm's fingers and pads are inside
    _, _, _, _, info = env.step(obs[:3])
    assert info["arm_collision"] and info["arm_clearance"] == 0.0 and info["collision"]
    for bad, match in (({"scene": [1, 2]}, "SphereScene"), ({"goal": [0, 0, 0]}, "keys")):
        with pytest.raises(ValueError, match=match):
            env.reset(seed=0, options=bad)
    with pytest.raises(ValueError, match="radii must be in"):
        SphereScene([[0.0, 0.0, 0.0]], [50.0])  # millimetres
    with pytest.raises(ValueError, match=r"centers \(M, 3\)"):
        SphereScene([0.0, 0.0, 0.0], [0.05])
    franka = gym.make("radp/FrankaReach-v0", obstacle="static").unwrapped
    _, info = franka.reset(seed=1, options={"scene": SphereScene.empty()})
    assert len(franka.scene()) == 0 and info["arm_clearance"] == float("inf")


def test_the_recipe_pads_scenes_and_refreshes_every_slot():
    ee, goal = torch.tensor([[0.0, 0.6, 0.2], [0.1, 0.6, 0.2]]), torch.tensor([[0.0, 0.8, 0.2], [0.1, 0.8, 0.2]])
    scenes = [SphereScene([[0.0, 0.7, 0.2]], [0.03]), SphereScene([[0.1, 0.7, 0.2], [0.3, 0.7, 0.2]], [0.03, 0.02])]
    avoid = SceneAvoidance(AvoidConfig(shield=ShieldConfig()), scenes, dt=0.0125, max_speed=0.8)
    assert (avoid.B, avoid.M) == (2, 2) and avoid.term.leaves()[0].spheres.centers[0, 1, 0] == 1e3  # padded far
    avoid.update(scenes, ee, goal)
    assert torch.equal(avoid.shield.current, ee)
    through = torch.stack([ee + (goal - ee) * k / 15 for k in range(16)], 1)  # straight through the spheres
    assert bool((avoid.term(through) > 0).all())
    with pytest.raises(ValueError, match="ee must have shape"):
        avoid.update(scenes, ee[:1], goal)
    with pytest.raises(ValueError, match="arm linearisations"):
        SceneAvoidance(AvoidConfig(arm=ArmConfig()), scenes, dt=0.0125, max_speed=0.8)


def test_the_example_reproduces_radp_eval_episode_for_episode(monkeypatch):
    """examples/scene_avoid.py (public names only) with its own term switched off takes the actions radp eval's
    RA-DP takes on the same seed, batch 1; with the term on it still acts."""
    sys.path.insert(0, str(ROOT / "examples"))
    import scene_avoid

    seed = 70000
    ok, actions = scene_avoid.main(seed, speed_weight=0.0)
    from radp_bench import rollout

    taken = []
    step = rollout.SamplerController.step
    monkeypatch.setattr(rollout.SamplerController, "step", lambda self, obs: taken.append(step(self, obs)) or taken[-1])
    policy = Policy.from_pretrained(shipped_checkpoint("reach-v3", "radp"))
    (r,) = run_episodes("radp", policy, [seed], "scene-v2", radp_scene(), RunConfig(batch=1, reference=False))
    assert len(actions) == len(taken) == r.steps and r.strict_success == ok
    assert np.abs(np.stack(actions) - np.concatenate(taken)).max() <= 1e-6


def _eval_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "radp_bench.cli", "eval", "--methods", "radp-unguided", "--obstacles", "none",
            "--episodes", "8", "--seed", "20000", "--run.batch", "2", "--run.no-reference", "--threads", "1",
            "--out", str(out), *extra]


def test_ctrl_c_writes_the_finished_batches_and_resume_finishes_the_same_run(tmp_path):
    env = {**os.environ, "RADP_PROGRESS": "1"}
    full = tmp_path / "full.json"
    assert subprocess.run(_eval_cmd(full), capture_output=True, timeout=600, env=env).returncode == 0
    part = tmp_path / "part.json"
    # Ctrl-C after the second batch: the process sends itself SIGINT at that moment (RADP_FAULT), which Python turns
    # into the KeyboardInterrupt a Ctrl-C gives (a thread watching the progress bar to send it from outside lagged
    # past the last batch on a busy CPU)
    ctrl_c = {**env, "RADP_FAULT": "eval:batch:2", "RADP_FAULT_SIGNAL": "INT"}
    out = subprocess.run(_eval_cmd(part), capture_output=True, text=True, timeout=600, env=ctrl_c,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # a suite started in the
    # background of a non-interactive shell ignores SIGINT, and its children inherit that: give the child Ctrl-C back
    assert out.returncode == 130 and "interrupted: wrote 4 finished episodes" in out.stderr, out.stderr[-500:]
    saved = json.loads(part.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c} in the JSON"))
    assert saved["complete"] is False and len(saved["episodes"]) == 4
    assert subprocess.run(_eval_cmd(part, "--resume"), capture_output=True, timeout=600, env=env).returncode == 0
    done = json.loads(part.read_text())
    assert done["complete"] is True and [e["seed"] for e in done["episodes"]] == list(range(20000, 20008))
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from compare_episodes import main as compare

    assert compare(str(full), str(part)) == 0  # resumed = uninterrupted, episode for episode
    out = subprocess.run(_eval_cmd(part, "--resume", "--episodes", "9"), capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "another config" in out.stderr


def test_a_new_option_reaches_the_term_from_the_command_line_and_the_json(tmp_path):
    """SightConfig.speed, added in radp_guide/recipe.py alone: flag, config file and term see it."""
    import tyro

    from radp_bench import cli
    from radp_guide import RepelSwept

    base, rest = cli._eval_defaults(["--radp.guide.avoid.sight.speed", "0.4"])
    cfg = tyro.cli(EvalConfig, args=rest, default=base, config=(tyro.conf.CascadeSubcommandArgs,))
    assert cfg.radp.guide.avoid.sight.speed == 0.4 and _roundtrip(cfg, tmp_path) == cfg
    scenes = [SphereScene([[0.0, 0.7, 0.2]], [0.03])]
    avoid = SceneAvoidance(cfg.radp.guide.avoid.__class__(sight=cfg.radp.guide.avoid.sight), scenes, 0.0125, 0.8)
    assert next(t for t in avoid.term.leaves() if isinstance(t, RepelSwept)).anchor_speed == 0.4
    default = SceneAvoidance(AvoidConfig(), scenes, 0.0125, 0.8)
    assert next(t for t in default.term.leaves() if isinstance(t, RepelSwept)).anchor_speed == 0.8


def test_gif_renders_the_first_episodes_of_each_cell(tmp_path):
    from radp_bench.evaluate import run_eval

    out = tmp_path / "run.json"
    run_eval(EvalConfig(methods=("expert",), obstacles=("static",), episodes=2, seed=5, gif=1, out=out,
                        run=RunConfig(batch=2, reference=False)), progress=False)
    gifs = sorted(tmp_path.glob("run_expert_static_*.gif"))
    assert [g.name for g in gifs] == ["run_expert_static_5.gif"] and gifs[0].stat().st_size > 10_000
    import imageio.v2 as imageio

    frames = imageio.mimread(gifs[0])
    assert len(frames) > 5 and frames[0].shape[:2] == (320, 320)


def test_record_writes_every_episodes_trajectory_next_to_the_json(tmp_path):
    from radp_bench.evaluate import run_eval, trajectories_path

    out = tmp_path / "run.json"
    run_eval(EvalConfig(methods=("expert",), obstacles=("static", "none"), episodes=2, seed=5, out=out,
                        run=RunConfig(batch=2, reference=False, record=True)), progress=False)
    episodes = {(d["method"], d["obstacle"], d["seed"]): d for d in json.loads(out.read_text())["episodes"]}
    with np.load(trajectories_path(out)) as tracks:
        assert sorted(tracks.files) == sorted(f"{m}/{o}/{s}" for m, o, s in episodes)
        for (m, o, s), d in episodes.items():
            t = tracks[f"{m}/{o}/{s}"]
            # one row per step: the tcp, then each sphere's centre (none without obstacles)
            assert t.shape == (d["steps"], 3 + (3 if o == "static" else 0))
            assert np.isclose(np.linalg.norm(np.diff(t[:, :3], axis=0), axis=1).sum(), d["path_length"], rtol=0.05)
    # without record, no archive
    out2 = tmp_path / "plain.json"
    run_eval(EvalConfig(methods=("expert",), obstacles=("none",), episodes=1, seed=5, out=out2,
                        run=RunConfig(batch=1, reference=False)), progress=False)
    assert not trajectories_path(out2).exists()


def test_a_recorded_episode_whose_obstacles_come_and_go_is_padded_with_nan():
    """An obstacle taken away mid-episode (the grasp-and-lift's ``vanish``) shortens the rows: the archive pads them
    (before, ``np.asarray`` of the ragged rows raised and ``radp eval --run.record`` lost the run)."""
    from radp_bench.evaluate import _track

    t = _track([[0.0, 0.1, 0.2, 1.0, 1.0, 1.0], [0.0, 0.1, 0.3]])
    assert t.shape == (2, 6) and np.isnan(t[1, 3:]).all() and not np.isnan(t[0]).any() and t[1, 2] == 0.3


def test_the_grasp_and_lift_defaults_have_no_slew_limit_on_metaworld_deltas():
    """``radp eval --task mw-pick-place-obstacles`` runs the pick preset: the scene's avoidance, but no 2 cm slew
    limit, which on MetaWorld's delta-and-gripper actions kept the gripper from closing (14 % against 94 %)."""
    cfg = task_default("mw-pick-place-obstacles")
    assert cfg == preset("pick-place") and cfg.obstacles == ("none", "mixed")
    assert cfg.radp.sampler.max_action_change is None and cfg.dp.sampler.max_action_change is None
    assert cfg.radp.guide.avoid.repel.form == radp_scene().guide.avoid.repel.form
    assert cfg.radp.guide.avoid.repel.margin == 0.025 and cfg.radp.guide.avoid.shield.margin == 0.0
    assert radp_scene().sampler.max_action_change == 0.02
    assert cfg.radp.guide.avoid.shield.smoothing == 0.0 and cfg.radp.sampler.step.eta == 1.0
    # the grasp is the policy's, for both methods: the same guide, each its own step
    assert cfg.radp.guide.grasp is not None and cfg.dp.guide == cfg.radp.guide
    assert cfg.dp.sampler.step.eta == 0.5


def test_metaworlds_wall_tasks_run_the_grasp_and_lifts_setting_by_default():
    """``radp eval --task pick-place-wall-v3`` / ``button-press-wall-v3`` run the grasp-and-lift's setting (the wall
    adds the predicted state under a latency, chosen on its real-time validation); the press task's guide has no
    grasp handling (nothing is grasped) and adds the line of sight (chosen on its validation), and is otherwise the
    same."""
    pick, press = task_default("pick-place-wall-v3"), task_default("button-press-wall-v3")
    assert pick == preset("pick-place-wall") and pick.obstacles == ("wall",)
    # the grasp-and-lift's setting, and under a latency each call conditioned on the predicted state
    assert replace(pick.radp, realtime=preset("pick-place").radp.realtime) == preset("pick-place").radp
    assert pick.radp.realtime.predict_state and not preset("pick-place").radp.realtime.predict_state
    assert pick.dp == preset("pick-place").dp
    assert press == preset("button-press-wall") and press.radp.guide.grasp is None and press.dp.guide.grasp is None
    assert pick.radp.guide.avoid.sight is None and press.radp.guide.avoid.sight is not None
    assert press.dp.guide == press.radp.guide  # Guided-DP gets the same guide
    unsighted = replace(press.radp.guide.avoid, sight=None)
    assert replace(press.radp.guide, grasp=pick.radp.guide.grasp, avoid=unsighted) == pick.radp.guide
    assert press.radp.sampler == pick.radp.sampler and press.dp.sampler == pick.dp.sampler
