"""Print the markdown tables of docs/notebook.md.

    python benchmarks/results_table.py runs/eval.json               # a `radp eval` JSON
    python benchmarks/results_table.py docs/img/speed_ablation.json  # a `benchmarks/ablations.py --what speed` JSON
"""

import json
import sys


def speed_table(d: dict) -> None:
    print("| method | speed (m/s) | normalised | success | 95% CI | mean collision steps |")
    print("| --- | --- | --- | --- | --- | --- |")
    for m, rows in d.items():
        for r in rows:
            lo, hi = r["success_ci95"]
            print(f"| {m} | {r['speed']} | {r['normalized_speed']:.3f} | {100 * r['success']:.0f}% | "
                  f"{100 * lo:.0f}-{100 * hi:.0f}% | {r['mean_collision_steps']:.2f} |")


def _pct(key):
    return lambda s: f"{100 * s[key]:.1f}%"


def _ci(key):
    return lambda s: f"{100 * s[key][0]:.1f}-{100 * s[key][1]:.1f}%"


def _num(key, fmt):
    return lambda s: format(s[key], fmt)


#: (header, cell formatter) of the results tables: strict success (issue #10 on) and the older tcp-only tables
_STRICT_COLUMNS = [
    ("strict success", _pct("strict_success")), ("95% CI", _ci("strict_success_ci95")),
    ("fail: tcp collision", _pct("strict_tcp_collision")), ("fail: arm collision", _pct("strict_arm_collision")),
    ("fail: goal missed", _pct("strict_goal_missed")), ("tcp-only success", _pct("success")),
    ("any arm contact", _pct("arm_collided_episodes")),
    ("jerk (m/s^3)", _num("jerk_mean", ".0f")), ("jerk p95 (m/s^3)", _num("jerk_p95", ".0f")),
    ("jerk / expert", _num("jerk_ratio_to_expert", ".2f")),
    ("path / expert", _num("path_ratio_to_expert", ".2f")),
    ("max target change (m)", _num("max_target_change_m", ".3f")),
    ("steps", _num("mean_steps", ".0f")), ("tick (ms, batch)", _num("tick_ms_median", ".1f")),
]
_TCP_COLUMNS = [
    ("success", _pct("success")), ("95% CI", _ci("success_ci95")), ("fail: collision", _pct("collision_failures")),
    ("fail: goal missed", _pct("goal_missed_failures")), ("collided (ee)", _pct("collided_episodes")),
    ("collided (arm, fcl)", _pct("arm_collided_episodes")), ("collision steps", _num("mean_collision_steps", ".2f")),
    ("min clearance (m)", _num("mean_min_clearance_m", ".3f")), ("path (m)", _num("mean_path_length_m", ".3f")),
    ("steps", _num("mean_steps", ".0f")), ("tick (ms, batch)", _num("tick_ms_median", ".1f")),
]


def main(path: str) -> None:
    d = json.loads(open(path).read())
    if "results" not in d:
        return speed_table(d)
    print(f"test seeds {d['test_seeds'][0]}..{d['test_seeds'][1]}, obstacle speed {d['obstacle_speed']} m/s, "
          f"settings {json.dumps(d['settings'])}\n")
    strict = any("strict_success" in s for s in d["results"].values())
    columns = _STRICT_COLUMNS if strict else _TCP_COLUMNS  # since issue #10: strict success first
    if strict and d.get("task", "reach-v3") != "reach-v3":  # joint-space tasks: joint-limit violations too
        columns = [*columns[:5], ("fail: joint limit", _pct("strict_joint_limit")),
                   ("joint-limit episodes", _pct("limit_violation_episodes")), *columns[5:]]
    print("| method | obstacle | episodes | " + " | ".join(h for h, _ in columns) + " |")
    print("| --- | --- | --- |" + " --- |" * len(columns))
    for key, s in d["results"].items():
        m, kind = key.split("/")
        print(f"| {m} | {kind} | {s['episodes']} | " + " | ".join(cell(s) for _, cell in columns) + " |")
    for m, t in d.get("tuning", {}).items():
        kinds = t.get("obstacles", ["static", "dynamic"])
        print(f"\nTuning of {m} on validation seeds {t['validation_seeds'][0]}..{t['validation_seeds'][1]} "
              f"({t.get('metric', 'success')} {' / '.join(kinds)}):\n")
        print(f"| setting | {' | '.join(kinds)} |\n| --- |{' --- |' * len(kinds)}")
        if "grid" in t:  # radp eval since the task interface: one record per setting
            rows = [(f"{g['guide']}/{g['form']}/eta={g['eta']}", g["scores"]) for g in t["grid"]]
        else:  # older JSONs (docs/data): "guide/form/eta=..." keys
            rows = list(t["scores_static_dynamic"].items())
        for k, scores in rows:
            print(f"| {k} | {' | '.join(f'{100 * v:.0f}%' for v in scores)} |")
        print(f"\nchosen: {t['chosen']}")


if __name__ == "__main__":
    main(sys.argv[1])
