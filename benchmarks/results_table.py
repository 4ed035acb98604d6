"""Print the markdown tables of docs/results.md.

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


def main(path: str) -> None:
    d = json.loads(open(path).read())
    if "results" not in d:
        return speed_table(d)
    print(f"test seeds {d['test_seeds'][0]}..{d['test_seeds'][1]}, obstacle speed {d['obstacle_speed']} m/s, "
          f"settings {json.dumps(d['settings'])}\n")
    strict = any("strict_success" in s for s in d["results"].values())
    if strict:  # since issue #10: strict success (tcp and whole arm clear) first, smoothness beside it
        print("| method | obstacle | episodes | strict success | 95% CI | fail: tcp collision | fail: arm collision "
              "| fail: goal missed | tcp-only success | jerk (m/s^3) | jerk / expert | path / expert "
              "| max target change (m) | steps | tick (ms, batch) |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for key, s in d["results"].items():
            m, kind = key.split("/")
            lo, hi = s["strict_success_ci95"]
            print(f"| {m} | {kind} | {s['episodes']} | {100 * s['strict_success']:.1f}% | "
                  f"{100 * lo:.1f}-{100 * hi:.1f}% | {100 * s['strict_tcp_collision']:.1f}% | "
                  f"{100 * s['strict_arm_collision']:.1f}% | "
                  f"{100 * s['strict_goal_missed']:.1f}% | {100 * s['success']:.1f}% | {s['jerk_mean']:.0f} | "
                  f"{s['jerk_ratio_to_expert']:.2f} | {s['path_ratio_to_expert']:.2f} | {s['max_target_change_m']:.3f} "
                  f"| {s['mean_steps']:.0f} | {s['tick_ms_median']:.1f} |")
    else:
        print("| method | obstacle | episodes | success | 95% CI | fail: collision | fail: goal missed | collided (ee) "
              "| collided (arm, fcl) | collision steps | min clearance (m) | path (m) | steps | tick (ms, batch) |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for key, s in d["results"].items():
            m, kind = key.split("/")
            lo, hi = s["success_ci95"]
            print(f"| {m} | {kind} | {s['episodes']} | {100 * s['success']:.1f}% | {100 * lo:.1f}-{100 * hi:.1f}% | "
                  f"{100 * s['collision_failures']:.1f}% | {100 * s['goal_missed_failures']:.1f}% | "
                  f"{100 * s['collided_episodes']:.1f}% | {100 * s['arm_collided_episodes']:.1f}% | "
                  f"{s['mean_collision_steps']:.2f} | {s['mean_min_clearance_m']:.3f} | "
                  f"{s['mean_path_length_m']:.3f} | {s['mean_steps']:.0f} | {s['tick_ms_median']:.1f} |")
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
