"""Compare the per-episode results of two ``radp eval`` JSONs (a refactor must leave them identical).

    python benchmarks/compare_episodes.py before.json after.json

Prints, per file pair, whether every episode's outcome fields are equal (floats compared exactly) and which
fields differ; exits 1 when any differ. Timing fields (tick_ms*) are ignored.
"""

import json
import sys

KEYS = ("method", "obstacle", "seed", "success", "failure", "collision_steps", "arm_collision_steps",
        "min_clearance", "min_arm_clearance", "path_length", "goal_reached", "steps")


def main(before: str, after: str) -> int:
    a = json.loads(open(before).read())["episodes"]
    b = json.loads(open(after).read())["episodes"]
    if len(a) != len(b):
        print(f"{len(a)} vs {len(b)} episodes")
        return 1
    diff = [k for k in KEYS if any(x.get(k) != y.get(k) for x, y in zip(a, b, strict=True))]
    print(f"{len(a)} episodes: {'identical' if not diff else 'differ in ' + ', '.join(diff)}")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
