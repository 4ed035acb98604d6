import json
import pickle

import pytest
import torch
from conftest import tiny_policy
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from radp_core import Policy


def _saved(tmp_path):
    p = tiny_policy(action_low=(-1.0, -2.0), action_high=(1.0, 2.0))
    p.obs_normalizer.fit(torch.randn(50, 4))
    p.action_normalizer.fit(torch.randn(50, 2))
    return p, p.save_pretrained(tmp_path / "ckpt")


def test_round_trip_gives_identical_outputs(tmp_path):
    p, d = _saved(tmp_path)
    q = Policy.from_pretrained(d)
    assert sorted(x.name for x in d.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    x, k, o = torch.randn(2, 8, 2), torch.randint(0, 32, (2, 8)), torch.randn(2, 2, 4)
    p.eval()
    with torch.no_grad():
        torch.testing.assert_close(p.predict_x0(x, k, o), q.predict_x0(x, k, o))
    assert q.config == p.config
    torch.testing.assert_close(q.action_normalizer.low, p.action_normalizer.low)


@pytest.mark.parametrize("mutation,match", [
    ("missing", "missing tensors"),
    ("extra", "unexpected tensors"),
    ("shape", "has shape"),
    ("nan", "NaN"),
])
def test_strict_loading(tmp_path, mutation, match):
    _, d = _saved(tmp_path)
    t = load_file(str(d / "model.safetensors"))
    key = next(iter(t))
    if mutation == "missing":
        del t[key]
    elif mutation == "extra":
        t["model.bogus"] = torch.zeros(1)
    elif mutation == "shape":
        t[key] = torch.zeros(*t[key].shape, 2)
    else:
        t[key] = torch.full_like(t[key], float("nan"))
    with safe_open(str(d / "model.safetensors"), "pt") as f:
        meta = f.metadata()  # the config digest kept: the tensors are what is wrong
    save_file(t, str(d / "model.safetensors"), metadata=meta)
    with pytest.raises(ValueError, match=match):
        Policy.from_pretrained(d)


def test_truncated_and_pickled_files_are_rejected(tmp_path):
    _, d = _saved(tmp_path)
    raw = (d / "model.safetensors").read_bytes()
    (d / "model.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="safetensors"):
        Policy.from_pretrained(d)
    # a pickle under the safetensors name is never unpickled
    class Boom:
        def __reduce__(self):
            return (exec, ("raise SystemExit('unpickled!')",))
    (d / "model.safetensors").write_bytes(pickle.dumps(Boom()))
    with pytest.raises(ValueError, match="safetensors"):
        Policy.from_pretrained(d)
    (d / "model.safetensors").unlink()
    torch.save({"x": torch.zeros(1)}, d / "pytorch_model.bin")
    with pytest.raises(ValueError, match="pickled checkpoints are never loaded"):
        Policy.from_pretrained(d)


def test_bad_config_files(tmp_path):
    _, d = _saved(tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        Policy.from_pretrained(d)
    bad = dict(cfg, policy=dict(cfg["policy"], _target_="os.system"))
    (d / "config.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="unknown key"):
        Policy.from_pretrained(d)
    bad = dict(cfg, schedule=dict(cfg["schedule"], num_train_steps=30))
    (d / "config.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="multiple of the horizon"):
        Policy.from_pretrained(d)
    with pytest.raises(ValueError, match="does not exist"):
        Policy.from_pretrained(tmp_path / "nope")
