"""Side by side with LeRobot's DiffusionPolicy: replan latency and latency per executed action (issue #13).

Each library runs in its own process (LeRobot 0.4.4 in its own virtual environment, made by
``benchmarks/lerobot_venv.sh``; radp in this one), both at the same network dims: Conv1D U-Net with down_dims
64/128/256, kernel 5, 8 groups, step embedding 64, horizon 16, two observation steps, 16 DDIM steps, 8 executed
actions, batch 1, untrained weights (timing does not depend on them), observation 6 and action 3 numbers (the
shipped reach-v3 network). The processes are timed in interleaved rounds: in each round every worker in turn runs
``--calls`` timed calls of each of its measurements while the others wait on their pipe, so no two compete for the
cores and drifts of this VM fall on all of them alike.

Measurements (milliseconds, median and p95 over all rounds):

- ``lerobot_replan``: ``DiffusionPolicy.diffusion.generate_actions`` (16 DDIM steps; what ``select_action`` runs
  once per 8 actions); per executed action = replan / 8;
- ``radp_dp_replan``: ``DiffusionPolicySampler.plan`` (our DP, 16 DDIM steps, 8 actions executed);
- ``radp_tick`` / ``radp_tick_jit`` / ``radp_guided_tick``: one RA-DP ``QueueSampler.step`` (one denoising step,
  one action executed) eager, TorchScript (``jit=True``), and guided (``Repel + SpeedLimit``, the correction
  applied at every tick, gradient through the network as in the paper);
- ``radp_guided_x0_jit_tick``: the same guided tick with the gradient w.r.t. the predicted clean actions
  (``gradient="x0"``, no backward pass through the network, so the frozen network serves it; the Panda task's
  setting; a different gradient from the paper's);
- ``radp_guided_compiled_tick``: the guided tick with ``QueueSampler(compile=True)`` (network, guide, gradient
  and guidance step as one compiled graph; compiled before timing);
- the same radp measurements inside LeRobot's venv (``radp@lerobot-venv``: radp from this checkout on the torch
  that LeRobot pins), so a torch version difference can be told apart from a library difference.

Usage::

    bash benchmarks/lerobot_venv.sh                       # once: .venv-lerobot (several GB)
    python benchmarks/vs_lerobot.py --json docs/data/perf/vs_lerobot.json [--rounds 6 --calls 20 --threads 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OBS_DIM, ACTION_DIM, H, N_OBS, N_ACT, DDIM_STEPS = 6, 3, 16, 2, 8, 16
DOWN_DIMS = (64, 128, 256)


def _lerobot_measures():
    import torch
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    half = OBS_DIM // 2  # observation.state + observation.environment_state = the same 6 numbers as ours
    cfg = DiffusionConfig(
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (half,)),
                        "observation.environment_state": PolicyFeature(FeatureType.ENV, (OBS_DIM - half,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))},
        horizon=H, n_obs_steps=N_OBS, n_action_steps=N_ACT, down_dims=DOWN_DIMS, kernel_size=5, n_groups=8,
        diffusion_step_embed_dim=64, noise_scheduler_type="DDIM", num_train_timesteps=64,
        num_inference_steps=DDIM_STEPS, device="cpu")
    torch.manual_seed(0)
    policy = DiffusionPolicy(cfg).eval()
    batch = {"observation.state": torch.randn(1, N_OBS, half),
             "observation.environment_state": torch.randn(1, N_OBS, OBS_DIM - half)}

    def replan():
        with torch.inference_mode():
            out = policy.diffusion.generate_actions(batch)
        assert out.shape == (1, N_ACT, ACTION_DIM)

    import lerobot
    info = {"library": f"lerobot {lerobot.__version__}", "torch": torch.__version__,
            "params": sum(p.numel() for p in policy.diffusion.unet.parameters())}
    return {"lerobot_replan_ms": replan}, info


def _radp_measures():
    import torch

    from radp_core import DiffusionPolicySampler, Policy, PolicyConfig, QueueSampler, ScheduleConfig, UNetConfig
    from radp_guide import Repel, SpeedLimit, Spheres

    torch.manual_seed(0)
    policy = Policy(PolicyConfig(obs_dim=OBS_DIM, action_dim=ACTION_DIM, horizon=H, n_obs_steps=N_OBS),
                    UNetConfig(down_dims=DOWN_DIMS, kernel_size=5, n_groups=8, step_embed_dim=64), ScheduleConfig())
    policy.obs_normalizer.fit(torch.rand(100, OBS_DIM))
    policy.action_normalizer.fit(torch.rand(100, ACTION_DIM))
    policy.eval().requires_grad_(False)
    obs = torch.rand(1, OBS_DIM)
    # a sphere just beside the planned path and a tight speed limit: the correction is applied at every tick
    guide = (Repel(Spheres(torch.tensor([[0.5, 0.5, 0.5]]), torch.tensor([0.05])), margin=1.0)
             + 0.5 * SpeedLimit(v_max=0.01, dt=0.0125, current=obs[0, :3]))
    tick, tick_jit = QueueSampler(policy, seed=0), QueueSampler(policy, seed=0, jit=True)
    guided = QueueSampler(policy, guide=guide, seed=0)
    # the same guided tick compiled as one graph (network, guide, gradient, step; radp_core.fast.compile_tick)
    compiled = QueueSampler(policy, guide=guide, seed=0, compile=True)
    # the gradient w.r.t. the predicted clean actions (no backward pass through the network), frozen network
    guided_x0 = QueueSampler(policy, guide=guide, seed=0, gradient="x0", jit=True)
    dp = DiffusionPolicySampler(policy, action_horizon=N_ACT, seed=0)
    for s in (tick, tick_jit, guided, guided_x0, compiled, dp):
        s.reset(obs)
    compiled.step(obs)  # compiles (tens of seconds)
    assert dp.plan().shape[-2] >= N_ACT

    def checked_guided():
        guided.step(obs)

    def checked_guided_x0():
        guided_x0.step(obs)

    info = {"library": "radp", "torch": torch.__version__, "ddim_steps_dp": DDIM_STEPS,
            "params": sum(p.numel() for p in policy.model.parameters())}
    measures = {"radp_dp_replan_ms": dp.plan, "radp_tick_ms": lambda: tick.step(obs),
                "radp_tick_jit_ms": lambda: tick_jit.step(obs), "radp_guided_tick_ms": checked_guided,
                "radp_guided_x0_jit_tick_ms": checked_guided_x0,
                "radp_guided_compiled_tick_ms": lambda: compiled.step(obs)}
    info["compiled_tick_fused"] = compiled.guidance.fused is not None  # False: it fell back to eager autograd
    return measures, info | {"_guided": guided, "_guided_x0": guided_x0}


def worker(kind: str, threads: int, warmup: int) -> None:
    """Serve timing requests on stdin/stdout: one line ``N`` -> one JSON line of N timed calls per measurement."""
    import torch

    sys.path.insert(0, str(HERE))
    from _timing import timer

    torch.set_num_threads(threads)
    measures, info = _lerobot_measures() if kind == "lerobot" else _radp_measures()
    guided, guided_x0 = info.pop("_guided", None), info.pop("_guided_x0", None)
    for fn in measures.values():
        timer(fn, warmup)
    if guided is not None:
        info["guided_ticks_corrected"] = int(guided.stats.guided)
        info["guided_x0_ticks_corrected"] = int(guided_x0.stats.guided)
    info["threads"] = torch.get_num_threads()
    print(json.dumps(info), flush=True)
    for line in sys.stdin:
        if line.strip() == "quit":
            break
        n = int(line)
        print(json.dumps({k: timer(fn, n) for k, fn in measures.items()}), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--lerobot-python", default=str(ROOT / ".venv-lerobot" / "bin" / "python"))
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--calls", type=int, default=20, help="timed calls per measurement, worker and round")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-radp-in-lerobot-venv", action="store_true", help="skip radp@lerobot-venv")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--worker", choices=["lerobot", "radp"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(a.worker, a.threads, a.warmup)
        return
    if not Path(a.lerobot_python).exists():
        sys.exit(f"--lerobot-python {a.lerobot_python} not found: run `bash benchmarks/lerobot_venv.sh` first")

    from _timing import median_p95

    env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS=str(a.threads))
    specs = {"lerobot": (a.lerobot_python, "lerobot"), "radp": (sys.executable, "radp")}
    if not a.no_radp_in_lerobot_venv:
        specs["radp@lerobot-venv"] = (a.lerobot_python, "radp")
    procs, infos = {}, {}
    for name, (py, kind) in specs.items():  # started one after another: each warms up alone
        p = subprocess.Popen([py, str(Path(__file__).resolve()), "--worker", kind, "--threads", str(a.threads),
                              "--warmup", str(a.warmup)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True, env=env, cwd=ROOT)
        line = p.stdout.readline()
        if not line:
            sys.exit(f"worker {name} ({py}) died during setup")
        procs[name], infos[name] = p, json.loads(line)
    samples: dict[str, dict[str, list[float]]] = {name: {} for name in procs}
    for r in range(a.rounds):
        for name, p in procs.items():
            p.stdin.write(f"{a.calls}\n")
            p.stdin.flush()
            for k, v in json.loads(p.stdout.readline()).items():
                samples[name].setdefault(k, []).extend(v)
        print(f"round {r + 1}/{a.rounds} done", file=sys.stderr, flush=True)
    for p in procs.values():
        p.stdin.write("quit\n")
        p.stdin.flush()
        p.wait(timeout=60)

    res: dict = {"workers": infos, "rounds": a.rounds, "calls": a.calls, "horizon": H, "ddim_steps": DDIM_STEPS,
                 "executed_actions_per_replan": N_ACT, "down_dims": list(DOWN_DIMS)}
    for name, s in samples.items():
        res[name] = median_p95(s)
    lr = res["lerobot"]["lerobot_replan_ms"]
    rows = [("LeRobot DiffusionPolicy replan", "lerobot", "lerobot_replan_ms", N_ACT)]
    for name in [n for n in procs if n != "lerobot"]:
        rows += [(f"{name}: DP replan", name, "radp_dp_replan_ms", N_ACT),
                 (f"{name}: RA-DP tick", name, "radp_tick_ms", 1),
                 (f"{name}: RA-DP tick (jit)", name, "radp_tick_jit_ms", 1),
                 (f"{name}: RA-DP guided tick", name, "radp_guided_tick_ms", 1),
                 (f"{name}: RA-DP guided tick (compiled)", name, "radp_guided_compiled_tick_ms", 1),
                 (f"{name}: RA-DP guided tick, x0 grad (jit)", name, "radp_guided_x0_jit_tick_ms", 1)]
    print(f"{'call':<36}{'torch':>14}{'median ms':>11}{'p95 ms':>9}{'ms/action':>11}{'LeRobot replan / this':>23}")
    table = []
    for label, name, key, per in rows:
        med, p95 = res[name][key], res[name][key.replace("_ms", "_p95_ms")]
        row = {"call": label, "worker": name, "torch": infos[name]["torch"], "median_ms": med, "p95_ms": p95,
               "ms_per_executed_action": med / per, "lerobot_replan_over_this": lr / med}
        table.append(row)
        print(f"{label:<36}{row['torch']:>14}{med:>11.2f}{p95:>9.2f}{med / per:>11.2f}{lr / med:>23.1f}")
    res["table"] = table
    for key, label in (("radp_guided_tick_ms", "eager"), ("radp_guided_compiled_tick_ms", "compile=True")):
        ratio = lr / res["radp"][key]
        res[f"guided_tick_{label.split('=')[0]}_over_lerobot_replan"] = ratio
        print(f"{'PASS' if ratio >= 20 else 'MISS'} RA-DP guided tick ({label}; gradient through the network, the "
              f"paper's) >= 20x faster than LeRobot's replan: {ratio:.1f}x")
    res["target_guided_tick_20x_faster_than_lerobot_replan"] = max(
        res["guided_tick_eager_over_lerobot_replan"], res["guided_tick_compile_over_lerobot_replan"]) >= 20
    x0 = lr / res["radp"]["radp_guided_x0_jit_tick_ms"]
    res["guided_x0_jit_tick_over_lerobot_replan"] = x0
    print(f"(the guided tick with the gradient w.r.t. x0 and the frozen network: {x0:.1f}x)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
