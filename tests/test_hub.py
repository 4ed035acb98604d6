"""Checkpoints by name (issue #32): Hub ids through huggingface_hub's cache layout, model cards, push_to_hub."""

import shutil

import pytest
import torch
from conftest import tiny_policy

from radp_core import Policy
from radp_core.policy import resolve_checkpoint


def _fake_hub_cache(cache, repo_id, folder, commit="0123456789abcdef0123456789abcdef01234567", ref="main"):
    """The layout huggingface_hub writes: models--org--name/{refs/<ref>, snapshots/<commit>/<files>}."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / ref).write_text(commit)
    shutil.copytree(folder, repo / "snapshots" / commit)
    return repo / "snapshots" / commit


def _saved(tmp_path):
    p = tiny_policy(action_low=(-1.0, -2.0), action_high=(1.0, 2.0))
    p.obs_normalizer.fit(torch.randn(50, 4))
    p.action_normalizer.fit(torch.randn(50, 2))
    return p, p.save_pretrained(tmp_path / "ckpt", model_card="# my policy\n")


def test_from_pretrained_resolves_a_hub_id_from_the_cache(tmp_path, monkeypatch):
    p, d = _saved(tmp_path)
    cache = tmp_path / "hub"
    snap = _fake_hub_cache(cache, "radp-org/reach-v3-radp", d)
    monkeypatch.chdir(tmp_path)  # "radp-org/reach-v3-radp" is not a folder here
    assert resolve_checkpoint("radp-org/reach-v3-radp", cache_dir=cache, local_files_only=True) == snap
    q = Policy.from_pretrained("radp-org/reach-v3-radp", cache_dir=cache, local_files_only=True)
    x, k, o = torch.randn(2, 8, 2), torch.randint(0, 32, (2, 8)), torch.randn(2, 2, 4)
    with torch.no_grad():
        torch.testing.assert_close(p.eval().predict_x0(x, k, o), q.predict_x0(x, k, o))
    # a revision (branch) resolves through its own ref
    _fake_hub_cache(cache / "b", "radp-org/other", d, commit="f" * 40, ref="v1")
    assert Policy.from_pretrained("radp-org/other", cache_dir=cache / "b", revision="v1", local_files_only=True)
    # the strict checks still apply to a cached checkpoint
    (snap / "config.json").write_text("{}")
    with pytest.raises(ValueError, match="not a radp policy config"):
        Policy.from_pretrained("radp-org/reach-v3-radp", cache_dir=cache, local_files_only=True)


def test_unknown_hub_id_names_the_id_and_the_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ValueError, match=r"'nobody/nothing' does not exist as a local folder.*Hub repository"):
        Policy.from_pretrained("nobody/nothing", cache_dir=tmp_path / "hub", local_files_only=True)


def test_a_local_folder_wins_over_a_hub_id(tmp_path, monkeypatch):
    _, d = _saved(tmp_path)
    (tmp_path / "org").mkdir()
    shutil.copytree(d, tmp_path / "org" / "name")
    monkeypatch.chdir(tmp_path)
    assert resolve_checkpoint("org/name", cache_dir=tmp_path / "empty", local_files_only=True).resolve() == (
        tmp_path / "org" / "name").resolve()
    assert Policy.from_pretrained("org/name", local_files_only=True) is not None


def test_model_card_written_kept_and_defaulted(tmp_path):
    p, d = _saved(tmp_path)
    assert (d / "README.md").read_text() == "# my policy\n"
    p.save_pretrained(d)  # re-saved without a card: the folder's card is kept
    assert (d / "README.md").read_text() == "# my policy\n"
    e = p.save_pretrained(tmp_path / "fresh")
    card = (e / "README.md").read_text()
    assert "library_name: radp" in card and "horizon 8" in card and "from_pretrained" in card


def test_push_to_hub_uploads_the_saved_folder(tmp_path, monkeypatch):
    import huggingface_hub

    calls = []

    class FakeApi:  # no network here: record what save_pretrained asks the Hub client to do
        def __init__(self, token=None):
            calls.append(("init", token))

        def create_repo(self, repo_id, private, exist_ok):
            calls.append(("create", repo_id, private, exist_ok))

        def upload_folder(self, repo_id, folder_path, allow_patterns, commit_message):
            from pathlib import Path
            calls.append(("upload", repo_id, sorted(x.name for x in Path(folder_path).iterdir()), allow_patterns))

    monkeypatch.setattr(huggingface_hub, "HfApi", FakeApi)
    p, _ = _saved(tmp_path)
    p.save_pretrained(tmp_path / "up", push_to_hub="me/reach", token="t")
    assert calls[0] == ("init", "t") and calls[1] == ("create", "me/reach", True, True)
    assert calls[2][:3] == ("upload", "me/reach", ["README.md", "config.json", "model.safetensors"])
    with pytest.raises(ValueError, match="push_to_hub must be a Hub model id"):
        p.save_pretrained(tmp_path / "up2", push_to_hub="not an id")


@pytest.mark.parametrize("name", ["reach-v3-radp", "reach-v3-dp", "reach-v3-radp-x0", "franka-reach-radp",
                                  "franka-reach-dp", "mw-pick-place-obstacles-radp", "mw-pick-place-obstacles-dp",
                                  "mw-button-press-v3-radp", "mw-button-press-v3-dp"])
def test_shipped_checkpoints_carry_a_model_card(name):
    from radp_bench.methods import CHECKPOINTS

    card = (CHECKPOINTS / name / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: radp") and "radp train" in card and "radp collect" in card
    assert "## Results" in card and "%" in card
    Policy.from_pretrained(CHECKPOINTS / name)  # the card does not disturb the strict load


def test_train_export_writes_a_model_card_with_the_command(tmp_path, monkeypatch):
    import sys

    from radp_bench.cli import main
    from radp_bench.data import collect_demos

    data = collect_demos(tmp_path / "d.zarr", n_episodes=3, episode_len=12, progress=False)
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "run"), "--steps", "2", "--batch-size", "4",
            "--checkpoint-every", "0", "--export", str(tmp_path / "exp")]
    monkeypatch.setattr(sys, "argv", ["radp", *argv])
    main(argv)
    card = (tmp_path / "exp" / "README.md").read_text()
    assert f"radp train --data {data}" in card and "3 demonstrations, 36 frames" in card and "at step 2" in card
