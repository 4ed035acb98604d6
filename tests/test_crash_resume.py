"""Kill a training process at exact moments of its checkpointing, resume it, and lose nothing.

``RADP_FAULT=<point>:<n>`` makes the n-th arrival at a fault point SIGKILL the process
(:func:`radp_core.atomic.fault`): during the write of the training state, between the state and the policy
export, between a checkpoint's two files, between the two renames of the folder swap. After each kill the run is
resumed and must end with the weights, metrics rows and policy of a run that was never interrupted.
"""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from radp_core import Policy

HERE = Path(__file__).parent
STEPS = 12  # checkpoints at steps 4 and 8, final at 12


def _run(out: Path, resume: bool, fault: str | None = None) -> int:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(HERE.parent)]))
    env.pop("RADP_FAULT", None)
    if fault:
        env["RADP_FAULT"] = fault
    proc = subprocess.run([sys.executable, str(HERE / "train_worker.py"), str(out), str(STEPS),
                           "resume" if resume else "fresh"], env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode not in (0, -signal.SIGKILL):
        raise AssertionError(proc.stderr[-3000:])
    return proc.returncode


def _metrics(out: Path) -> list[list[str]]:
    rows = [r.split(",") for r in (out / "metrics.csv").read_text().strip().splitlines()]
    return [r[:3] for r in rows]  # step, loss, lr (seconds differ)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    assert _run(out, resume=False) == 0
    return out


@pytest.mark.parametrize("fault", [
    "write:state.safetensors:2",   # while the second training state is being written (data written, not renamed)
    "train:after-state:1",         # state at step 4 written, policy not yet exported
    "save_pretrained:between:1",   # export at step 4: config.json written, weights not
    "swap:policy:2",               # export at step 8: old policy folder moved aside, new one not yet in place
    "train:after-state:3",         # the final state written, the final policy not
])
def test_killed_training_resumes_with_nothing_lost(tmp_path, reference, fault):
    out = tmp_path / "run"
    assert _run(out, resume=False, fault=fault) == -signal.SIGKILL, "the fault point was never reached"
    logged = _metrics(out)  # every row logged before the kill is on disk, under its header
    assert logged[0] == ["step", "loss", "lr"] and len(logged) >= 3
    assert logged[1:] == _metrics(reference)[1:len(logged)]
    # whatever the moment, what is on disk is a consistent earlier checkpoint or clearly not one
    if (out / "policy").exists():
        Policy.from_pretrained(out / "policy")
    elif list(out.glob("policy.old-*")):
        # killed between the two renames: loading renames the complete previous checkpoint back into place
        old = next(out.glob("policy.old-*"))
        step4 = Policy.from_pretrained(out / "policy")
        assert not old.exists() and (out / "policy").is_dir()
        assert all(torch.isfinite(v).all() for v in step4.state_dict().values())
    assert list(tmp_path.glob("run.lock")), "the killed run's lock is left behind (stale: its pid is gone)"
    assert _run(out, resume=True) == 0
    ref = load_file(str(reference / "train_state/state.safetensors"))
    got = load_file(str(out / "train_state/state.safetensors"))
    assert ref.keys() == got.keys()
    for k in ref:
        assert torch.equal(ref[k], got[k]), k
    assert _metrics(out) == _metrics(reference)
    a, b = Policy.from_pretrained(reference / "policy"), Policy.from_pretrained(out / "policy")
    for (k, v), (_, w) in zip(a.state_dict().items(), b.state_dict().items(), strict=True):
        assert torch.equal(v, w), k
    leftovers = sorted(p.name for p in out.iterdir())
    assert leftovers == ["metrics.csv", "policy", "train_state"], leftovers
    assert sorted(p.name for p in (out / "train_state").iterdir()) == ["state.safetensors"]
