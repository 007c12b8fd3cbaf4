"""The pretraining cache cannot serve a stale or broken model.

``common.pretrain_cache.pretrained_checkpoint`` keys its cache by (dataset, seed, flags, the data's identity, the
pretraining code's hash), splits ``--pretrain-flags`` as a shell would, and never keeps a run that failed or a
checkpoint with non-finite weights.
"""

import os
import shlex
import shutil

import h5py
import numpy as np
import pytest
import torch

import common.pretrain_cache as pretrain_cache
from common.checkpoint import load_checkpoint, save_checkpoint
from common.datasets import data_identity
from common.envs import DatasetError
from common.model import DecisionTransformer, DTConfig
from common.pretrain_cache import pretrained_cache_dir, pretrained_checkpoint

TINY = ("--hidden-size 16 --n-layer 1 --n-head 1 --batch-size 8 --context 4 --eval-every 10 --eval-episodes 1 "
        "--log-every 5 --warmup-steps 5 --num-updates 3")  # fmt: skip


@pytest.fixture(autouse=True)
def isolated_caches(tmp_path, monkeypatch):
    monkeypatch.setenv("PUREDT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "d4rl"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def write_hopper_file(path, reward=1.0, nan_row=None, n=120):
    """A small Hopper-shaped D4RL file: episodes of 30 steps, constant reward (NaN at ``nan_row``)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rng = np.random.default_rng(0)
    rewards = np.full(n, reward, np.float32)
    if nan_row is not None:
        rewards[nan_row] = np.nan
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, 11)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
        f["rewards"] = rewards
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = np.arange(n) % 30 == 29
    return str(path)


def test_data_identity_follows_the_file_and_not_a_generated_file_appearing(tmp_path):
    path = write_hopper_file(tmp_path / "data.hdf5")
    first = data_identity("hopper-medium-v2", path)
    assert first == data_identity("hopper-medium-v2", path)  # unchanged file, same identity
    write_hopper_file(tmp_path / "data.hdf5", reward=2.0, n=150)  # fixed / replaced
    assert data_identity("hopper-medium-v2", path) != first
    # a generated stand-in is identified by its parameters: generating it must not change the key
    generated = data_identity("hopper-random-v2", generated_steps=500, seed=1)
    assert "500 steps seed 1" in generated
    # D4RL's own file appearing in its cache takes precedence, and the identity says so
    write_hopper_file(tmp_path / "d4rl" / "hopper_random-v2.hdf5")
    assert data_identity("hopper-random-v2", generated_steps=500, seed=1).startswith("d4rl-cache ")


def test_flags_are_split_as_a_shell_would_and_quoting_does_not_change_the_key(tmp_path):
    path = write_hopper_file(tmp_path / "my data" / "hopper file.hdf5")
    flags, run_dir, identity = pretrained_cache_dir("hopper-medium-v2", 1, f"--dataset-path '{path}' --num-updates 3")
    assert flags == ["--dataset-path", path, "--num-updates", "3"] and os.path.abspath(path) in identity
    same = pretrained_cache_dir("hopper-medium-v2", 1, f'--dataset-path="{path}"  --num-updates  3')
    assert same[2] == identity  # '=' or a space, single or double quotes: the same data
    with pytest.raises(DatasetError, match="--pretrain-flags.*quotation"):
        pretrained_cache_dir("hopper-medium-v2", 1, "--dataset-path '/unclosed")
    with pytest.raises(DatasetError, match="no data for 'hopper-medium-v2'"):  # said before any pretraining
        pretrained_cache_dir("hopper-medium-v2", 1, "--num-updates 3")


def test_a_replaced_dataset_gets_a_new_pretraining_never_the_old_model(tmp_path, capfd):
    path = write_hopper_file(tmp_path / "my data" / "hopper.hdf5")  # a space in the path: shlex quoting
    flags = f"--dataset-path {shlex.quote(path)} {TINY}"
    first = pretrained_checkpoint("hopper-medium-v2", 1, flags, cuda=False)
    assert "pretraining first" in capfd.readouterr().out
    assert pretrained_checkpoint("hopper-medium-v2", 1, flags, cuda=False) == first
    assert "using cached pretrained checkpoint" in capfd.readouterr().out
    _, ckpt = load_checkpoint(first)
    assert ckpt["dataset_source"] == f"d4rl-hdf5:{os.path.abspath(path)}"

    write_hopper_file(path, reward=5.0)  # the dataset is fixed: same path, other content
    second = pretrained_checkpoint("hopper-medium-v2", 1, flags, cuda=False)
    assert "pretraining first" in capfd.readouterr().out and second != first
    # a new key, so a new pretraining on the new file (the old entry is no longer reachable)
    assert os.path.dirname(second) != os.path.dirname(first) and os.path.exists(second)


def test_a_model_trained_by_code_that_has_since_changed_is_not_reused(tmp_path, monkeypatch):
    """After a fix to the model (its embeddings' initialisation, say), a pretraining cached before the fix must not
    reach a finetuning run. The key follows the pretraining's code: same code, same key; one edited line, a new key."""
    root = tmp_path / "checkout"
    for name in pretrain_cache.PRETRAINING_SOURCES:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(os.path.join(pretrain_cache.REPO_ROOT, name), root / name)
    monkeypatch.setattr(pretrain_cache, "REPO_ROOT", str(root))
    flags = f"--dataset-path {shlex.quote(write_hopper_file(tmp_path / 'data.hdf5'))} {TINY}"
    _, before, _ = pretrained_cache_dir("hopper-medium-v2", 1, flags)
    assert pretrained_cache_dir("hopper-medium-v2", 1, flags)[1] == before
    model = root / "common" / "model.py"
    model.write_text(model.read_text().replace("nn.init.zeros_", "nn.init.ones_", 1) + "\n")
    _, after, _ = pretrained_cache_dir("hopper-medium-v2", 1, flags)
    assert after != before and os.path.dirname(after) == os.path.dirname(before)


def test_a_failed_pretraining_is_not_cached(tmp_path, capfd):
    path = write_hopper_file(tmp_path / "bad.hdf5", nan_row=40)
    flags = f"--dataset-path {path} {TINY}"
    _, run_dir, _ = pretrained_cache_dir("hopper-medium-v2", 1, flags)
    with pytest.raises(SystemExit, match="pretraining failed.*nothing was cached"):
        pretrained_checkpoint("hopper-medium-v2", 1, flags, cuda=False)
    assert "'rewards' is not finite at row 40" in capfd.readouterr().err
    assert not os.path.exists(run_dir)


def test_a_cached_checkpoint_with_non_finite_weights_is_discarded(tmp_path, capfd):
    path = write_hopper_file(tmp_path / "data.hdf5")
    flags = f"--dataset-path {path} {TINY}"
    _, run_dir, _ = pretrained_cache_dir("hopper-medium-v2", 1, flags)
    # what an older version cached after a diverged pretraining: finished, all NaN
    model = DecisionTransformer(DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, max_length=4))
    save_checkpoint(os.path.join(run_dir, "checkpoint.pt"), model, finished=True)
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    for value in ckpt["model_state"].values():
        value.fill_(float("nan"))
    torch.save(ckpt, os.path.join(run_dir, "checkpoint.pt"))

    result = pretrained_checkpoint("hopper-medium-v2", 1, flags, cuda=False)
    out = capfd.readouterr().out
    assert "discarding cached pretrained checkpoint" in out and "pretraining first" in out
    model, _ = load_checkpoint(result)  # refuses non-finite weights, so this is a fresh, finite one
    assert all(torch.isfinite(p).all() for p in model.parameters())
