"""Print the markdown tables of docs/results.md from a `radp eval` JSON: python benchmarks/results_table.py FILE."""

import json
import sys


def main(path: str) -> None:
    d = json.loads(open(path).read())
    print(f"test seeds {d['test_seeds'][0]}..{d['test_seeds'][1]}, obstacle speed {d['obstacle_speed']} m/s, "
          f"settings {json.dumps(d['settings'])}\n")
    print("| method | obstacle | episodes | success | 95% CI | fail: collision | fail: goal missed | collided (ee) "
          "| collided (arm, fcl) | collision steps | min clearance (m) | path (m) | steps | tick (ms, batch) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for key, s in d["results"].items():
        m, kind = key.split("/")
        lo, hi = s["success_ci95"]
        print(f"| {m} | {kind} | {s['episodes']} | {100 * s['success']:.1f}% | {100 * lo:.1f}-{100 * hi:.1f}% | "
              f"{100 * s['collision_failures']:.1f}% | {100 * s['goal_missed_failures']:.1f}% | "
              f"{100 * s['collided_episodes']:.1f}% | {100 * s['arm_collided_episodes']:.1f}% | "
              f"{s['mean_collision_steps']:.2f} | {s['mean_min_clearance_m']:.3f} | {s['mean_path_length_m']:.3f} | "
              f"{s['mean_steps']:.0f} | {s['tick_ms_median']:.1f} |")
    for m, t in d.get("tuning", {}).items():
        print(f"\nTuning of {m} on validation seeds {t['validation_seeds'][0]}..{t['validation_seeds'][1]} "
              "(success static / dynamic):\n")
        print("| setting | static | dynamic |\n| --- | --- | --- |")
        for k, (a, b) in t["scores_static_dynamic"].items():
            print(f"| {k} | {100 * a:.0f}% | {100 * b:.0f}% |")
        print(f"\nchosen: {t['chosen']}")


if __name__ == "__main__":
    main(sys.argv[1])
