"""The schedule of the MetaWorld Table I subset (issue #14): collect, train, evaluate periodically; resumable.

For every task of :data:`TABLE` (three per difficulty group of Seo et al. 2022, as the 3D Diffusion Policy paper
lists the groups: :data:`GROUPS`) and both methods (RA-DP and DP, the same network and budget):

1. ``radp collect --task mw-<name> --n-episodes 10`` (MetaWorld's scripted expert, ``--episode-len`` steps each);
2. ``radp train`` with ``--snapshot-every`` (the EMA policy kept every ``steps / evals`` steps), resumed from its
   training state when a previous session stopped it;
3. every snapshot evaluated on ``--episodes`` seeded episodes (test seeds from 10000, obstacle-free, unguided):
   success per snapshot, the mean of the best five (the paper's protocol) and the final snapshot's, in
   ``docs/data/metaworld/<name>_<method>.json``, written as each run finishes.

With ``--obs points`` the same schedule runs the point-cloud half of Table I (issue #31): the ``mw-pc-<name>`` tasks
(MetaWorld's corner4 depth camera, 256 points; :mod:`radp_bench.envs.metaworld_tasks`), whose demonstrations store
the points in the zarr and whose networks get DP3's encoder (:mod:`radp_core.encoder`), so "dp" is DP3: DP with that
encoder. Its runs go to ``runs/metaworld-pc`` and ``docs/data/metaworld_pc`` unless ``--runs`` / ``--data-out`` say
otherwise.

Everything already on disk is skipped (demonstrations, finished trainings, evaluated snapshots: each run keeps
``evals.json`` as they finish, and evaluated runs), so the script can be stopped and rerun until the table is
complete.

Usage::

    python benchmarks/metaworld_table.py --threads 2    # the table's budget: 2000 steps at batch 64, 10 evaluations
    # two processes, one per method, on a 2-core machine (collect first, so they do not both collect):
    python benchmarks/metaworld_table.py --collect-only
    python benchmarks/metaworld_table.py --methods radp --threads 1 &
    python benchmarks/metaworld_table.py --methods dp --threads 1
    python benchmarks/metaworld_table.py --tasks button-press-v3 --steps 20 --evals 2 --episodes 2   # a smoke run
    # the point-cloud table: RA-DP against DP3 on the same 12 tasks, one thread
    python benchmarks/metaworld_table.py --obs points --threads 1
    # Table III: RA-DP at mix ratios 0.0 ... 1.0 on three easy tasks, two training seeds (same budget)
    python benchmarks/metaworld_table.py --tasks button-press-v3 drawer-open-v3 reach-v3 \\
        --mix-ratios 0 0.2 0.4 0.6 0.8 1.0 --train-seeds 0 1 --eval-last 1
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from radp_bench.evaluate import RunConfig, run_episodes, summarize, wilson
from radp_core import Policy

#: MetaWorld's 50 tasks by difficulty (Seo et al. 2022, as listed by Ze et al. 2024, 3D Diffusion Policy)
GROUPS = {
    "medium": ["basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer", "peg-insert-side",
               "push-wall", "soccer", "sweep", "sweep-into"],
    "hard": ["assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"],
    "very hard": ["shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"],
}  # "easy": the other 28
#: the subset of Table I run here: three tasks per group
TABLE = {"easy": ["button-press-v3", "drawer-open-v3", "reach-v3"],
         "medium": ["basketball-v3", "hammer-v3", "sweep-into-v3"],
         "hard": ["assembly-v3", "pick-place-v3", "push-v3"],
         "very hard": ["shelf-place-v3", "stick-pull-v3", "disassemble-v3"]}


def task_id(name: str, a: argparse.Namespace) -> str:
    """The registered task of a MetaWorld name: ``mw-<name>`` (state) or ``mw-pc-<name>`` (point clouds)."""
    return f"mw-pc-{name}" if a.obs == "points" else f"mw-{name}"


def _radp(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "radp_bench.cli", *args], check=True)


def collect(name: str, a: argparse.Namespace) -> Path:
    """The task's demonstrations, collected once (``radp collect`` writes its dataset atomically)."""
    demos = a.runs / name / "demos.zarr"
    if not demos.exists():
        _radp("collect", "--task", task_id(name, a), "--out", str(demos), "--n-episodes", str(a.demos),
              "--episode-len", str(a.episode_len), "--seed", "0")
    return demos


def _train_seconds(run: Path) -> float:
    """Wall time of the training, summed over resumed segments (metrics.csv restarts its clock per segment)."""
    total, last = 0.0, 0.0
    with open(run / "metrics.csv") as f:
        for row in csv.DictReader(f):
            t = float(row["seconds"])
            if t < last:
                total += last
            last = t
    return total + last


#: the paper's Table I (state observations, 10 demos, %): group means over its 50 tasks
PAPER_TABLE1 = {"easy": (78.9, 91.0), "medium": (50.6, 50.6), "hard": (68.2, 75.8), "very hard": (55.1, 47.0)}
#: the point-cloud half of Table I: (DP3, RA-DP) per group
PAPER_TABLE1_PC = {"easy": (90.9, 93.3), "medium": (61.6, 66.9), "hard": (31.7, 42.7), "very hard": (49.0, 71.4)}
#: the averages over all 50 tasks, (baseline, RA-DP): from state and from point clouds
PAPER_AVERAGE = {"state": (63.2, 66.1), "points": (58.3, 68.6)}
#: the paper's Table III (easy tasks, %): RA-DP success by mix ratio
PAPER_TABLE3 = {0.0: 21.9, 0.2: 56.6, 0.4: 58.6, 0.6: 66.3, 0.8: 62.6, 1.0: 65.4}

#: the training defaults (TrainConfig): the Table I RA-DP run is also Table III's point (0.6, seed 0)
DEFAULT_MIX, DEFAULT_SEED = 0.6, 0


def label(method: str, mix: float = DEFAULT_MIX, seed: int = DEFAULT_SEED) -> str:
    """Run name: ``radp`` / ``dp`` at the defaults, else ``radp-mix0.2-seed1`` (Table III)."""
    if method == "dp" or (abs(mix - DEFAULT_MIX) < 1e-9 and seed == DEFAULT_SEED):
        return method if seed == DEFAULT_SEED else f"{method}-seed{seed}"
    return f"{method}-mix{mix:.1f}-seed{seed}"


def run_one(name: str, method: str, a: argparse.Namespace, mix: float = DEFAULT_MIX,
            seed: int = DEFAULT_SEED) -> dict:
    tag = label(method, mix, seed)
    out_json = a.data_out / f"{name}_{tag}.json"
    if out_json.exists():
        print(f"[skip] {out_json} exists", flush=True)
        return json.loads(out_json.read_text())
    demos = collect(name, a)
    run = a.runs / name / tag
    every = max(a.steps // a.evals, 1)
    final = run / "snapshots" / f"step_{a.steps:06d}"
    if not final.exists():
        resume = ["--resume"] if (run / "train_state" / "state.safetensors").is_file() else []
        _radp("train", "--task", task_id(name, a), "--data", str(demos), "--method", method, "--out", str(run),
              "--steps", str(a.steps), "--batch-size", str(a.batch_size), "--snapshot-every", str(every),
              "--threads", str(a.threads), "--seed", str(seed),
              *(["--mix-ratio", str(mix)] if method == "radp" else []), *resume)
    seeds = list(range(10_000, 10_000 + a.episodes))
    evals = []
    snaps = sorted((run / "snapshots").iterdir())
    # each snapshot's evaluation is kept in the run as it finishes, so a stopped run goes on from the next one
    cache_path = run / "evals.json"
    cache = json.loads(cache_path.read_text()) if cache_path.is_file() else {}
    eval_seconds = 0.0
    for snap in snaps[-a.eval_last:] if a.eval_last else snaps:
        key = f"{snap.name}:{a.episodes}"
        if key not in cache:
            ts = time.perf_counter()
            policy = Policy.from_pretrained(snap)
            s = summarize(run_episodes("radp-unguided" if method == "radp" else "dp", policy, seeds, "none",
                                       run=RunConfig(batch=min(a.episodes, 50), reference=False, arm_check=False),
                                       task=task_id(name, a)))
            cache[key] = {"step": int(snap.name.split("_")[1]), "success": s["success"], "ci95": s["success_ci95"],
                          "seconds": round(time.perf_counter() - ts, 1)}
            cache_path.write_text(json.dumps(cache, indent=1) + "\n")
        evals.append({k: cache[key][k] for k in ("step", "success", "ci95")})
        eval_seconds += cache[key].get("seconds", 0.0)
        print(f"[eval] {name} {method} {snap.name}: {evals[-1]['success']:.2f}", flush=True)
    top5 = sorted((e["success"] for e in evals), reverse=True)[:5]
    res = {"task": name, "method": method, "mix_ratio": mix if method == "radp" else None, "train_seed": seed,
           "demos": a.demos, "steps": a.steps, "batch_size": a.batch_size,
           "episodes": a.episodes, "evals": evals, "top5_mean": float(np.mean(top5)), "final": evals[-1]["success"],
           "train_seconds": round(_train_seconds(run), 1), "eval_seconds": round(eval_seconds, 1),
           "threads": a.threads, "obs": a.obs}
    a.data_out.mkdir(parents=True, exist_ok=True)
    out_json.write_text(json.dumps(res, indent=1) + "\n")
    return res


def _mix(r: dict) -> float:
    m = r.get("mix_ratio")
    return DEFAULT_MIX if m is None else float(m)


def _load(data: Path) -> dict[tuple[str, str], dict]:
    return {(r["task"], label(r["method"], _mix(r), r.get("train_seed", DEFAULT_SEED))): r
            for r in (json.loads(f.read_text()) for f in sorted(data.glob("*.json")))}


def group_of(task: str) -> str:
    """The difficulty group of a v3 task (:data:`GROUPS`; every task not listed there is "easy")."""
    base = task.removesuffix("-v3")
    return next((g for g, ts in GROUPS.items() if base in ts), "easy")


def all_tasks() -> list[str]:
    """MetaWorld's 50 v3 tasks, the :data:`TABLE` subset first, then the rest with the groups in turn (so a run
    stopped part-way covers every group)."""
    from radp_bench.envs.metaworld_tasks import metaworld_task_names

    names = metaworld_task_names()
    subset = [t for ts in zip(*TABLE.values(), strict=True) for t in ts]
    rest = {g: [t for t in names if group_of(t) == g and t not in subset] for g in ("very hard", "hard", "medium",
                                                                                   "easy")}
    order = []
    while any(rest.values()):
        for g in rest:
            if rest[g]:
                order.append(rest[g].pop(0))
    return subset + order


#: task -> its difficulty group in :data:`TABLE`
GROUP_OF = {t: g for g, ts in TABLE.items() for t in ts}


def pooled_final(rs: list[dict]) -> tuple[float, tuple[float, float]]:
    """The final policies' success pooled over the runs' episodes: (rate, 95 % Wilson interval)."""
    k = sum(round(r["final"] * r["episodes"]) for r in rs)
    n = sum(r["episodes"] for r in rs)
    return k / n, wilson(k, n)


def plot_table1(runs: dict, path: Path) -> None:
    """Per task of :data:`TABLE` run by both methods: final success (bars, 95 % Wilson intervals) and the mean
    of the best five evaluations (markers), RA-DP beside DP."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for ts in TABLE.values() for t in ts if (t, "radp") in runs and (t, "dp") in runs]
    x = np.arange(len(tasks))
    fig, ax = plt.subplots(figsize=(max(6.0, 0.75 * len(tasks) + 2), 3.4))
    for dx, method, name, color in ((-0.2, "radp", "RA-DP", "tab:blue"), (0.2, "dp", "DP", "tab:orange")):
        rs = [runs[(t, method)] for t in tasks]
        final = np.array([100 * r["final"] for r in rs])
        ci = np.array([pooled_final([r])[1] for r in rs]) * 100
        ax.bar(x + dx, final, 0.4, color=color, alpha=0.8, label=f"{name} final",
               yerr=[final - ci[:, 0], ci[:, 1] - final], capsize=2, error_kw={"lw": 0.8})
        ax.plot(x + dx, [100 * r["top5_mean"] for r in rs], "k_", ms=10, mew=2)
    ax.plot([], [], "k_", ms=10, mew=2, label="best-5 mean")
    ax.set_xticks(x, [f"{t.removesuffix('-v3')}\n({GROUP_OF[t]})" for t in tasks], fontsize=7)
    ax.set_yticks(range(0, 101, 20))
    ax.set(ylabel="success (%)", ylim=(0, 122),
           title="MetaWorld, 10 demos, 2000 steps at batch 64, 50 test episodes per evaluation")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8, ncols=3, loc="upper center")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"wrote {path}")


def report_all(runs: dict, baseline: str = "DP") -> None:
    """Every task both methods have finished (of all 50), by difficulty group (:func:`group_of`) and on average:
    the final policy's success pooled over the group's episodes with its 95 % interval, and the best-5 mean, beside
    the paper's row of the same observation (state, or point clouds where ``baseline`` is DP3)."""
    done = sorted(t for (t, tag) in runs if tag == "radp" and (t, "dp") in runs)
    obs = "points" if baseline == "DP3" else "state"
    groups = PAPER_TABLE1_PC if obs == "points" else PAPER_TABLE1
    print(f"| group | tasks done | RA-DP final [95 % CI] | {baseline} final [95 % CI] | RA-DP best-5 | "
          f"{baseline} best-5 | paper RA-DP / {baseline} ({'point cloud' if obs == 'points' else 'state'}) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for g in (*TABLE, "all"):
        ts = [t for t in done if g == "all" or group_of(t) == g]
        if not ts:
            continue
        r, d = [runs[(t, "radp")] for t in ts], [runs[(t, "dp")] for t in ts]
        (fr, (rl, rh)), (fd, (dl, dh)) = pooled_final(r), pooled_final(d)
        base, ours = groups.get(g, PAPER_AVERAGE[obs])
        paper = f"{ours} / {base} %"
        print(f"| {g} | {len(ts)} | {100 * fr:.1f} % [{100 * rl:.0f}-{100 * rh:.0f}] | {100 * fd:.1f} % "
              f"[{100 * dl:.0f}-{100 * dh:.0f}] | {100 * np.mean([x['top5_mean'] for x in r]):.1f} % | "
              f"{100 * np.mean([x['top5_mean'] for x in d]):.1f} % | {paper} |")


def report(data: Path, plot: Path | None, plot1: Path | None = None) -> None:
    """Print the markdown tables of docs/notebook.md from the JSON files in ``data`` (plot Table I to ``plot1``,
    Table III to ``plot``)."""
    runs = _load(data)
    report_all(runs, "DP3" if any(r.get("obs") == "points" for r in runs.values()) else "DP")
    print()
    if plot1 is not None:
        plot_table1(runs, plot1)
    print("| group | task | RA-DP best-5 mean | RA-DP final | DP best-5 mean | DP final | train min (RA-DP / DP) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    per_group: dict[str, list[tuple[dict, dict]]] = {g: [] for g in TABLE}
    for task, g in GROUP_OF.items():
        r, d = runs.get((task, "radp")), runs.get((task, "dp"))
        if r is None or d is None:
            continue
        per_group[g].append((r, d))
        print(f"| {g} | {task} | {100 * r['top5_mean']:.0f} % | {100 * r['final']:.0f} % | "
              f"{100 * d['top5_mean']:.0f} % | {100 * d['final']:.0f} % | "
              f"{r.get('train_seconds', 0) / 60:.0f} / {d.get('train_seconds', 0) / 60:.0f} |")
    print()
    print("| group | tasks run | RA-DP best-5 / final | DP best-5 / final | final, pooled episodes: 95 % CI RA-DP / DP "
          "| paper RA-DP / DP (all the group's tasks) |")
    print("| --- | --- | --- | --- | --- | --- |")

    def pooled(rs):
        lo, hi = pooled_final(rs)[1]
        return f"{100 * lo:.0f}-{100 * hi:.0f} %"

    for g, pairs in per_group.items():
        if not pairs:
            continue
        m = {k: 100 * np.mean([(r if k[0] == "r" else d)[k[1:]] for r, d in pairs])
             for k in ("rtop5_mean", "rfinal", "dtop5_mean", "dfinal")}
        print(f"| {g} | {len(pairs)} | {m['rtop5_mean']:.1f} / {m['rfinal']:.1f} % | {m['dtop5_mean']:.1f} / "
              f"{m['dfinal']:.1f} % | {pooled([r for r, _ in pairs])} / {pooled([d for _, d in pairs])} | "
              f"{PAPER_TABLE1[g][1]} / {PAPER_TABLE1[g][0]} % |")
    easy = [(t, r) for (t, _), r in runs.items() if t in TABLE["easy"] and r["method"] == "radp"]
    has_study = any(tag.startswith("radp-mix") for _, tag in runs)
    rows = []
    for mix in sorted({_mix(r) for _, r in easy}) if has_study else []:
        sel = [r for _, r in easy if abs(_mix(r) - mix) < 1e-9]
        if not sel:
            continue
        per_task = {t: [r["final"] for _, r in sorted(((r.get("train_seed", DEFAULT_SEED), r) for tt, r in easy
                                                        if tt == t and abs(_mix(r) - mix) < 1e-9),
                                                       key=lambda sr: sr[0])] for t in TABLE["easy"]}
        rows.append((mix, len(sel), per_task, *pooled_final(sel)))
    if rows:
        print()
        print("| mix ratio | runs (tasks x seeds) | " + " | ".join(f"{t} (final, per seed)" for t in TABLE["easy"])
              + " | final, pooled | 95 % CI | paper |")
        print("| --- | --- | " + " | ".join("---" for _ in TABLE["easy"]) + " | --- | --- | --- |")
        for mix, nr, per_task, f, (lo, hi) in rows:
            cells = [" / ".join(f"{100 * v:.0f}" for v in vs) + " %" if vs else "-" for vs in per_task.values()]
            print(f"| {mix:.1f} | {nr} | " + " | ".join(cells) + f" | {100 * f:.1f} % | "
                  f"{100 * lo:.0f}-{100 * hi:.0f} % | {PAPER_TABLE3.get(round(mix, 1), float('nan'))} % |")
        if plot is not None:
            import matplotlib

            matplotlib.use("Agg")
            import matplotlib.pyplot as plt

            x = [r[0] for r in rows]
            fig, ax = plt.subplots(figsize=(5.5, 3.4))
            ax.errorbar(x, [100 * r[3] for r in rows], yerr=[[max(0.0, 100 * (r[3] - r[4][0])) for r in rows],
                        [max(0.0, 100 * (r[4][1] - r[3])) for r in rows]], marker="o", capsize=3,
                        label="ours: final, pooled (95 % CI)")
            for t in TABLE["easy"]:
                pts = [(r[0], 100 * np.mean(r[2][t])) for r in rows if r[2][t]]
                ax.plot([p[0] for p in pts], [p[1] for p in pts], marker=".", lw=0.8, alpha=0.7,
                        label=f"{t} (mean over seeds)")
            ax.plot(list(PAPER_TABLE3), list(PAPER_TABLE3.values()), "k--", marker="x", label="paper, Table III")
            ax.set(xlabel="mix ratio (share of independent per-action levels)", ylabel="success (%)",
                   title="RA-DP on easy MetaWorld tasks", ylim=(0, 104))
            ax.legend(fontsize=8)
            fig.tight_layout()
            plot.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(plot, dpi=120)
            print(f"wrote {plot}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=[t for ts in zip(*TABLE.values(), strict=True) for t in ts],
                    help="default: the 12 tasks of TABLE, one group after another in turn")
    ap.add_argument("--all", action="store_true",
                    help="all 50 v3 tasks (issue #31): the subset first, then the rest, groups in turn")
    ap.add_argument("--methods", nargs="+", default=["radp", "dp"], choices=["radp", "dp"])
    ap.add_argument("--demos", type=int, default=10)
    ap.add_argument("--episode-len", type=int, default=200)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--evals", type=int, default=10, help="periodic evaluations per run")
    ap.add_argument("--eval-last", type=int, default=0,
                    help="evaluate only the last N snapshots (0: all; Table III: 1, the final policy)")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--obs", choices=["state", "points"], default="state",
                    help="observations: MetaWorld's state, or depth-camera points (the DP3 half of Table I)")
    ap.add_argument("--runs", type=Path, default=None, help="default runs/metaworld (runs/metaworld-pc for points)")
    ap.add_argument("--data-out", type=Path, default=None,
                    help="default docs/data/metaworld (docs/data/metaworld_pc for points)")
    ap.add_argument("--collect-only", action="store_true", help="only collect every task's demonstrations")
    ap.add_argument("--mix-ratios", nargs="+", type=float, default=None,
                    help="Table III: train RA-DP at each ratio (and each --train-seeds) instead of --methods")
    ap.add_argument("--train-seeds", nargs="+", type=int, default=[DEFAULT_SEED])
    ap.add_argument("--report", action="store_true", help="print the tables of docs/notebook.md from --data-out")
    ap.add_argument("--plot", type=Path, default=None, help="with --report: the Table III plot")
    ap.add_argument("--plot-table1", type=Path, default=None, help="with --report: the per-task Table I plot")
    a = ap.parse_args()
    pc = a.obs == "points"
    a.runs = a.runs or Path("runs/metaworld-pc" if pc else "runs/metaworld")
    a.data_out = a.data_out or Path("docs/data/metaworld_pc" if pc else "docs/data/metaworld")
    torch.set_num_threads(a.threads)
    if a.all:
        a.tasks = all_tasks()
    if a.report:
        report(a.data_out, a.plot, a.plot_table1)
        return
    if a.collect_only:
        for name in a.tasks:
            print(f"[demos] {collect(name, a)}", flush=True)
        return
    if a.mix_ratios is not None:
        runs = [(name, "radp", mix, seed) for name in a.tasks for seed in a.train_seeds for mix in a.mix_ratios]
    else:
        runs = [(name, m, DEFAULT_MIX, seed) for name in a.tasks for m in a.methods for seed in a.train_seeds]
    for name, method, mix, seed in runs:
        r = run_one(name, method, a, mix, seed)
        print(f"[done] {name} {label(method, mix, seed)}: top-5 mean {r['top5_mean']:.2f}, final {r['final']:.2f}",
              flush=True)


if __name__ == "__main__":
    main()
