"""Compare the per-episode results of two ``radp eval`` JSONs (a refactor must leave them identical).

    python benchmarks/compare_episodes.py before.json after.json [--subset]

Episodes are matched by (method, obstacle, seed). Prints whether every matched episode's outcome fields are equal
(floats compared exactly) and which fields differ; exits 1 when any differ or when the files hold different
episodes. ``--subset``: ``after`` may hold fewer episodes than ``before`` (e.g. the first batch of a 200-episode
run: every batch starts its own sampler, so it reruns alone). Timing fields (tick_ms*) are ignored.
"""

import json
import sys

KEYS = ("method", "obstacle", "seed", "success", "failure", "collision_steps", "arm_collision_steps",
        "min_clearance", "min_arm_clearance", "path_length", "goal_reached", "steps", "strict_success",
        "jerk_mean", "shield_steps", "reference_path_length", "reference_jerk_mean")


def _episodes(path: str) -> dict:
    return {(e["method"], e["obstacle"], e["seed"]): e for e in json.loads(open(path).read())["episodes"]}


def main(before: str, after: str, subset: bool = False) -> int:
    a, b = _episodes(before), _episodes(after)
    if not set(b) <= set(a) or (not subset and set(a) != set(b)):
        print(f"different episodes: {len(set(a) - set(b))} only in {before}, {len(set(b) - set(a))} only in {after}")
        return 1
    diff = sorted({k for key in b for k in KEYS if k in a[key] and a[key].get(k) != b[key].get(k)})
    print(f"{len(b)} episodes: {'identical' if not diff else 'differ in ' + ', '.join(diff)}")
    return 1 if diff else 0


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a != "--subset"]
    sys.exit(main(*args[:2], subset="--subset" in sys.argv[1:]))
