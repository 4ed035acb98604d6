"""A few hundred fuzzed config files and weight files: the loader raises only ValueError (the benchmark script
benchmarks/fuzz_checkpoints.py runs >= 10,000)."""

import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent.parent / "benchmarks"))

from fuzz_checkpoints import make_fuzzers  # noqa: E402


def test_fuzzed_configs_and_weights_raise_only_value_error(tmp_path):
    outcomes: Counter = Counter()
    # derandomized: with fresh random draws a run can hold no loadable input (one CI run of three here did)
    fuzz_config, fuzz_weights = make_fuzzers(tmp_path, 200, outcomes, derandomize=True)
    fuzz_config()
    fuzz_weights()
    assert outcomes["ValueError"] > 100  # the mutations really are rejected, and some inputs really load
    assert outcomes["loaded"] > 0


def test_fuzzed_training_states_raise_only_value_error_before_the_first_step(tmp_path):
    from fuzz_checkpoints import make_state_fuzzer

    outcomes: Counter = Counter()
    make_state_fuzzer(tmp_path, 60, outcomes)()
    assert outcomes["state ValueError"] > 20 and sum(outcomes.values()) == 60
