"""``radp eval``: optional tuning on validation seeds, then the test seeds of every method on every obstacle kind.

Its options are one validated dataclass, :class:`EvalConfig`, nesting one config per component: the run options
every method shares (:class:`~radp_bench.methods.RunConfig`), each checkpoint kind's setting
(:class:`~radp_bench.methods.MethodConfig` ``radp`` for RA-DP, ``dp`` for Guided-DP / RTC / DP: checkpoint, guide,
sampler) and the tuning (:class:`~radp_bench.tuning.TuneConfig`, None: off). The defaults are the best tested
setting (:func:`radp_bench.presets.radp_scene`, :func:`~radp_bench.presets.guided_dp_scene`); :func:`preset`
builds the config of a published headline. The output JSON holds the resolved config itself (``"config"``,
loadable with :func:`load_config`), the tuning, the summaries and every episode.

:func:`run_eval` shows a progress bar, writes the finished batches atomically when interrupted (Ctrl-C) and
continues such a file with ``resume=True``.
"""

from __future__ import annotations

import json
import sys
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch

from radp_bench.guides import GuideSpec, LevelWeight, SceneGuide
from radp_bench.methods import (
    Method,
    MethodConfig,
    RunConfig,
    check_latency,
    check_policy_for_env,
    preflight,
    reference_motion,
    run_episodes,
    run_method,
)
from radp_bench.metrics import json_safe, summarize, table, wilson
from radp_bench.presets import PRESETS, guided_dp_scene, radp_scene
from radp_bench.rollout import EpisodeResult
from radp_bench.task import get_task
from radp_bench.tuning import TuneConfig, best, tuning_grid
from radp_core import Policy
from radp_core.atomic import check_writable, fault, locked, write_bytes, write_text
from radp_core.config_io import from_json_object, read_json_object, to_json_object
from radp_guide._checks import check_fields

__all__ = [
    "Method", "MethodConfig", "RunConfig", "EvalConfig", "TuneConfig", "EpisodeResult", "run_episodes", "run_method",
    "summarize", "wilson", "run_eval", "preset", "load_config", "check_policy_for_env", "check_latency",
    "reference_motion", "GuideSpec", "LevelWeight", "SceneGuide",
]


@dataclass
class EvalConfig:
    """Evaluate methods on a task and write a JSON of per-episode and aggregate metrics (``radp eval``)."""

    task: str = "reach-v3"
    """registered task (radp_bench.task.task_names())"""
    methods: tuple[Method, ...] = (Method.RADP, Method.GUIDED_DP)
    """any of radp (guided queue), guided-dp, guided-dp-rtc (needs a latency), dp (unguided), radp-unguided, expert"""
    obstacles: tuple[str, ...] = ("scene-v2",)
    """obstacle kinds of the task"""
    episodes: int = 100
    """test episodes per method and obstacle kind"""
    seed: int = 10_000
    """first test seed (validation seeds used for tuning are 0 .. tune.val_episodes-1)"""
    out: Path = Path("runs/eval.json")
    """the JSON to write (atomically; an interrupted run writes its finished batches there too)"""
    resume: bool = False
    """continue an interrupted run written at --out (the same config; its finished batches are kept)"""
    gif: int = 0
    """write GIFs of the first N episodes of each method and obstacle kind next to --out (MuJoCo rendering)"""
    threads: int = 0
    """torch CPU threads (0 = torch's default)"""
    run: RunConfig = field(default_factory=RunConfig)
    """how episodes run, the same for every method"""
    radp: MethodConfig = field(default_factory=radp_scene)
    """RA-DP's setting (radp, radp-unguided): checkpoint, guide, sampler"""
    dp: MethodConfig = field(default_factory=guided_dp_scene)
    """the DP checkpoint's setting (guided-dp, guided-dp-rtc, dp): checkpoint, guide, sampler"""
    tune: TuneConfig | None = None
    """tune eta (and the repulsion form) per guided method on validation seeds first (None: off)"""

    def __post_init__(self) -> None:
        check_fields(self)
        task = get_task(self.task)
        try:
            self.methods = tuple(Method(m) for m in self.methods)
        except ValueError as e:
            raise ValueError(f"--methods: {e}; choose from {[m.value for m in Method]}") from None
        self.obstacles, self.out = tuple(self.obstacles), Path(self.out)
        if not self.methods:
            raise ValueError("--methods: give at least one method")
        for o in self.obstacles:
            if o not in task.obstacle_kinds:
                raise ValueError(f"--obstacles: {o!r} is not an obstacle kind of task {self.task!r} "
                                 f"{task.obstacle_kinds}")
        for name, low in (("episodes", 1), ("threads", 0), ("gif", 0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"--{name} must be an int >= {low}, got {v!r}")
        if self.out.is_dir():
            raise ValueError(f"--out: {str(self.out)!r} is a folder; give the path of the JSON file to write")
        check_writable(self.out, "--out")  # a read-only folder, or a file where a folder should be: now, not at the end
        if Method.GUIDED_DP_RTC in self.methods and self.run.latency is None:
            raise ValueError("--methods guided-dp-rtc needs --run.latency N or measured (without a delay it is "
                             "guided-dp)")
        if self.tune is not None:
            if self.seed < self.tune.val_episodes:
                raise ValueError(f"test seeds from --seed {self.seed} overlap the validation seeds "
                                 f"0..{self.tune.val_episodes - 1}")
            missing = [o for o in self.tune.obstacles if o not in task.obstacle_kinds]
            if missing:
                raise ValueError(f"--tune.obstacles {self.tune.obstacles}: task {self.task!r} lacks {missing}")
        for m in self.methods:
            # a missing or broken checkpoint fails now, before any episode; a task's shipped default that does not
            # exist (a task without shipped checkpoints, e.g. a MetaWorld task, while --radp.checkpoint is yet to be
            # read from the flags over this default config) fails in check(), naming the flag
            if m.checkpoint is not None and not (self.setting(m).checkpoint is None
                                                 and not self.checkpoint(m).exists()):
                Policy.read_config(self.checkpoint(m))
            sampler = self.setting(m).sampler
            if m.checkpoint == "dp" and (sampler.candidates is not None or sampler.compile):
                raise ValueError(f"--dp.sampler.candidates / --dp.sampler.compile: options of the RA-DP queue, not of "
                                 f"{m.value!r}")
        if self.resume:
            _resumed(self)  # the file to continue exists and was written with this config

    def check(self) -> None:
        """What only loading and running can check, before any episode: each checkpoint loaded in full and fitted to
        the task's environment, and each method run for two steps on each obstacle kind with its whole setting
        (:func:`~radp_bench.methods.preflight`: guide, sampler, real-time options, task and checkpoint together);
        with ``gif``, one frame rendered. ``ValueError`` naming the options. ``radp eval`` and :func:`run_eval` call
        it first."""
        task = get_task(self.task)
        loaded: dict[Path, Policy] = {}
        for m in self.methods:
            policy = None
            if m.checkpoint is not None:
                path = self.checkpoint(m)
                if path not in loaded:
                    try:
                        loaded[path] = Policy.from_pretrained(path)
                    except ValueError as e:
                        raise ValueError(f"--{m.checkpoint}.checkpoint: {e}") from None
                policy = loaded[path]
            for kind in self.obstacles:
                try:
                    preflight(task, m, policy, kind, self.setting(m), self.run)
                except ValueError as e:
                    opts = f"--{m.checkpoint}.* settings" if m.checkpoint else "the run options"
                    raise ValueError(f"--methods {m.value} with {opts}: {e}") from None
        if self.gif:
            try:
                import imageio.v2  # noqa: F401

                env = task.make_env(self.obstacles[0], render_mode="rgb_array", render_size=(32, 32))
                env.reset(seed=0)
                env.render()
            except Exception as e:  # noqa: BLE001 - any failure to render is this option's
                raise ValueError(f"--gif {self.gif}: cannot render ({type(e).__name__}: {e}); MuJoCo needs MUJOCO_GL="
                                 "osmesa (or egl) on a machine without a screen") from None

    def setting(self, method: Method) -> MethodConfig:
        """The :class:`MethodConfig` ``method`` runs with: ``radp`` for the RA-DP checkpoint's methods, else ``dp``."""
        return self.radp if method.checkpoint == "radp" else self.dp

    def checkpoint(self, method: Method) -> Path:
        return self.setting(method).checkpoint_path(get_task(self.task).checkpoint_task or self.task,
                                                    method.checkpoint)


def preset(name: str, **overrides) -> EvalConfig:
    """The config of a published headline (:data:`radp_bench.presets.PRESETS`: ``scene-v2``, ``presets-v2``,
    ``franka``): its task, obstacle kinds and each method's own setting; ``overrides``: other EvalConfig fields."""
    if name not in PRESETS:
        raise ValueError(f"--preset: unknown preset {name!r}; presets: {sorted(PRESETS)}")
    task, obstacles, settings = PRESETS[name]
    return EvalConfig(**{"task": task, "obstacles": obstacles, "radp": settings["radp"](), "dp": settings["dp"](),
                         **overrides})


def task_default(task: str) -> EvalConfig:
    """What ``radp eval --task TASK`` runs without other flags: the task's preset where it has one, else the
    defaults with the obstacle-free kind."""
    for name, (t, _, _) in PRESETS.items():
        if t == task:
            return preset(name)
    kinds = get_task(task).obstacle_kinds
    return EvalConfig(task=task, obstacles=("scene-v2",) if "scene-v2" in kinds else ("none",))


def load_config(path: str | Path, base: EvalConfig | None = None) -> EvalConfig:
    """An :class:`EvalConfig` from a TOML or JSON file with its schema (the ``"config"`` object of an output JSON, or
    the file itself); keys it leaves out keep ``base``'s values (default: :func:`task_default` of its task)."""
    p = Path(path)
    if p.suffix == ".toml":
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ValueError(f"--config: {p} does not exist") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"--config: {p} is not valid TOML: {e}") from None
    else:
        data = read_json_object(p)
        if "config" in data and "episodes" in data and isinstance(data["config"], dict):
            data = data["config"]  # an output JSON of radp eval
    if base is None:
        task = data.get("task", "reach-v3")
        base = task_default(task) if isinstance(task, str) else EvalConfig()
    return from_json_object(EvalConfig, data, str(p), base=base)


def config_json(cfg: EvalConfig) -> dict:
    """The resolved config as a JSON object (:func:`load_config` reads it back)."""
    return json_safe(to_json_object(cfg))


# ------------------------------------------------------------------------------------------------ running


def _load_policies(cfg: EvalConfig, task) -> dict[Method, Policy | None]:
    policies, loaded = {}, {}
    env = None
    for m in cfg.methods:
        if m.checkpoint is None:
            policies[m] = None
            continue
        path = cfg.checkpoint(m)
        if path not in loaded:
            if cfg.setting(m).checkpoint is None and not path.exists():
                raise ValueError(f"task {cfg.task!r} has no shipped {m.checkpoint} checkpoint ({path}): give one with "
                                 f"--{m.checkpoint}.checkpoint PATH")
            loaded[path] = Policy.from_pretrained(path)
            env = env or task.make_env(cfg.obstacles[0])
            try:
                check_policy_for_env(loaded[path], env)
            except ValueError as e:
                raise ValueError(f"--{m.checkpoint}.checkpoint {str(path)!r}: {e}") from None
        policies[m] = loaded[path]
    return policies


def _tune(cfg: EvalConfig, task, policies) -> tuple[dict[Method, MethodConfig], dict]:
    settings = {m: cfg.setting(m) for m in cfg.methods}
    tuning = {}
    if cfg.tune is None:
        return settings, tuning
    t = cfg.tune
    val_seeds = list(range(t.val_episodes))
    run = replace(cfg.run, arm_check=t.metric == "strict_success", reference=False)
    for m in cfg.methods:
        if not m.guided:
            continue
        grid = tuning_grid(settings[m], t)
        rows = []
        for label, setting in grid:
            s = [summarize(run_episodes(m, policies[m], val_seeds, o, setting, run, task))[t.metric]
                 for o in t.obstacles]
            rows.append({**label, "scores": s})
            print(f"[tune] {m.value} {label}: {' '.join(f'{o} {v:.2f}' for o, v in zip(t.obstacles, s, strict=True))}",
                  flush=True)
        i = best([r["scores"] for r in rows], [r["eta"] for r in rows])
        settings[m] = grid[i][1]
        tuning[m.value] = {"validation_seeds": [0, t.val_episodes - 1], "obstacles": list(t.obstacles),
                           "metric": t.metric, "grid": rows, "chosen": json_safe(to_json_object(settings[m]))}
    return settings, tuning


def _episode_json(r: EpisodeResult) -> dict:
    return json_safe({k: v for k, v in asdict(r).items() if k != "trajectory"})


def _episode_from_json(d: dict) -> EpisodeResult:
    """An episode written by :func:`_episode_json` (``null`` back to the field's non-finite default: nan or inf)."""
    defaults = {f.name: f.default for f in fields(EpisodeResult)}
    return EpisodeResult(**{k: (defaults[k] if v is None else v) for k, v in d.items()})


def _resumed(cfg: EvalConfig) -> list[dict]:
    """The finished episodes of the interrupted run at ``cfg.out`` (``ValueError`` unless it exists and was written
    with the same config, ``resume`` aside)."""
    if not cfg.out.exists():
        raise ValueError(f"--resume: {str(cfg.out)!r} does not exist (nothing to continue)")
    old = read_json_object(cfg.out)
    saved, now = dict(old.get("config", {}), resume=True), {**config_json(cfg), "resume": True}
    if saved != now:
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        raise ValueError(f"--resume: {str(cfg.out)!r} was written with another config (differs in {diff}); run "
                         "the same command with --resume, or another --out")
    return list(old.get("episodes", []))


def run_eval(cfg: EvalConfig, progress: bool = True, check: bool = True) -> dict:
    """``radp eval``: optional tuning on validation seeds, then the test seeds; writes ``cfg.out``.

    Returns the summary (``{"config", "tuning", "results": {"method/obstacle": summarize(...)}, ...}``). On
    ``KeyboardInterrupt`` the finished batches are written to ``cfg.out`` (``"complete": false``) and the interrupt
    is raised again; ``cfg.resume`` continues such a file. ``check``: run :meth:`EvalConfig.check` first (False:
    the caller did). ``<out>.lock`` is held meanwhile: a second run writing
    the same file gets :class:`~radp_core.atomic.OutputLocked` (exit 2) before any episode."""
    with locked(cfg.out, "--out"):  # one writer per output file, refused before any work
        if check:
            cfg.check()
        return _run_eval(cfg, progress)


def _run_eval(cfg: EvalConfig, progress: bool) -> dict:
    from tqdm import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    task = get_task(cfg.task)
    cfg_json = config_json(cfg)
    done = _resumed(cfg) if cfg.resume else []
    policies = _load_policies(cfg, task)
    settings, tuning = _tune(cfg, task, policies)
    test_seeds = list(range(cfg.seed, cfg.seed + cfg.episodes))
    summary: dict = {"config": cfg_json, "test_seeds": [cfg.seed, cfg.seed + cfg.episodes - 1],
                     "settings": {m.value: json_safe(to_json_object(settings[m])) for m in cfg.methods},
                     "tuning": tuning, "results": {}}
    episodes: list[dict] = []
    cells = [(m, kind) for m in cfg.methods for kind in cfg.obstacles]
    bar = tqdm(total=len(cells) * cfg.episodes, unit="ep", desc="radp eval", disable=not progress, file=sys.stderr,
               dynamic_ncols=True)
    strict = [0, 0]

    def count(rs):
        strict[0] += sum(r.strict_success for r in rs)
        strict[1] += len(rs)
        bar.update(len(rs))
        bar.set_postfix_str(f"strict {strict[0] / strict[1]:.1%} of {strict[1]}")

    tracks: dict[str, np.ndarray] = {}  # with run.record: "method/obstacle/seed" -> (T, 3 + 3 M) m

    def write(complete: bool):
        body = {**summary, "complete": complete, "episodes": episodes}
        write_text(cfg.out, json.dumps(json_safe(body), indent=1, allow_nan=False) + "\n")
        if tracks:
            _write_trajectories(cfg, tracks)

    def keep(batch):
        episodes.extend(_episode_json(r) for r in batch)
        tracks.update({f"{r.method}/{r.obstacle}/{r.seed}": _track(r.trajectory) for r in batch if r.trajectory})
        count(batch)
        fault("eval:batch")  # tests: a Ctrl-C (RADP_FAULT_SIGNAL=INT) after an exact number of batches

    try:
        for m, kind in cells:
            prior = [d for d in done if d["method"] == m.value and d["obstacle"] == kind]
            rs = [_episode_from_json(d) for d in prior]
            if rs:
                keep(rs)
            finished = {r.seed for r in rs}
            todo = [s for s in test_seeds if s not in finished]
            frames: dict[int, list] = {}
            gif = cfg.gif if not rs else 0
            rs += run_episodes(m, policies[m], todo, kind, settings[m], cfg.run, task, on_batch=keep,
                               render=gif, frames=frames)
            rs.sort(key=lambda r: r.seed)
            summary["results"][f"{m.value}/{kind}"] = summarize(rs)
            _write_gifs(cfg, m, kind, frames)
    except KeyboardInterrupt:
        bar.close()
        write(complete=False)
        print(f"interrupted: wrote {len(episodes)} finished episodes to {cfg.out}; continue with the same command and "
              "--resume", file=sys.stderr, flush=True)
        raise
    bar.close()
    order = {(m.value, k): i for i, (m, k) in enumerate(cells)}
    episodes.sort(key=lambda d: (order[(d["method"], d["obstacle"])], d["seed"]))
    write(complete=True)
    return summary


def _track(rows: list) -> np.ndarray:
    """One recorded episode's rows (end-effector, then the spheres present at that step) as (T, 3 + 3 M), M the
    most spheres present at any step, NaN where fewer were (an obstacle put in or taken away mid-episode)."""
    out = np.full((len(rows), max(len(r) for r in rows)), np.nan)
    for t, r in enumerate(rows):
        out[t, : len(r)] = r
    return out


def trajectories_path(out: Path) -> Path:
    """Where ``radp eval --run.record`` writes the episodes' trajectories: ``<out stem>_trajectories.npz``."""
    return out.with_name(f"{out.stem}_trajectories.npz")


def _write_trajectories(cfg: EvalConfig, tracks: dict[str, np.ndarray]) -> None:
    """The recorded episodes (``RunConfig.record``) as one compressed NumPy archive next to ``cfg.out``: one array
    per episode, named ``method/obstacle/seed``, of shape (T, 3 + 3 M) metres: per step the end-effector, then
    the M sphere centres, NaN for the spheres not present at that step (``np.load(path)[name]``). Episodes
    continued from an interrupted run (``--resume``) were not recorded and are not in it."""
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **tracks)
    write_bytes(trajectories_path(cfg.out), buf.getvalue())


def _write_gifs(cfg: EvalConfig, method: Method, kind: str, frames: dict[int, list]) -> None:
    if not frames:
        return
    import imageio.v2 as imageio

    for seed, fs in frames.items():
        path = cfg.out.with_name(f"{cfg.out.stem}_{method.value}_{kind}_{seed}.gif")
        imageio.mimsave(path, [np.asarray(f) for f in fs[::2]], duration=0.05, loop=0)  # every other step
        print(f"wrote {path}", file=sys.stderr)


def print_summary(summary: dict, out: Path) -> None:
    """The compact table of a finished run and where it was written."""
    print(table(summary["results"]))
    print(f"wrote {out}")
