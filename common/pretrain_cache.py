"""The pretraining cache: the checkpoint a finetuning script starts from when it is given no --pretrained-path.

``pretrained_checkpoint`` runs ``pretrain_dt.py`` as a subprocess (one at a time per cache entry, under a lock) and
caches its checkpoint under ``<PureDT cache>/pretrained/``, keyed by the dataset, seed, flags, the identity of the data
the flags make pretrain_dt.py read (found by a small parser of its flags, ``_flag_value``) and a hash of the
pretraining's code. Apart from ``common/checkpoint.py`` so that the checkpoint files know nothing of datasets: this
module imports ``common/checkpoint.py``, ``common/datasets.py`` and ``common/envs.py``, and none of them imports it.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import shlex
import shutil
import subprocess
import sys
from typing import Optional

import torch

from common.checkpoint import checkpoint_problem
from common.datasets import DEFAULT_GENERATED_STEPS, data_identity
from common.envs import DatasetError, puredt_cache_root


def _flag_value(tokens: list[str], name: str, default):
    """The value of ``--name VALUE`` or ``--name=VALUE`` (dashes or underscores) in ``tokens``; the last one wins,
    as with tyro; else ``default``."""
    spellings = {f"--{name}", f"--{name.replace('-', '_')}"}
    value = default
    for i, token in enumerate(tokens):
        key, eq, rest = token.partition("=")
        if key in spellings:
            value = rest if eq else (tokens[i + 1] if i + 1 < len(tokens) else default)
    return value


def pretraining_data_identity(env_id: str, seed: int, flags: list[str]) -> str:
    """``data_identity`` of the data ``pretrain_dt.py`` reads with these flags (its --dataset-path, --minari-download,
    --generated-steps, --seed; the flags come after ``--seed seed`` on its command line, so theirs win)."""
    try:
        generated_steps = int(_flag_value(flags, "generated-steps", DEFAULT_GENERATED_STEPS))
        data_seed = int(_flag_value(flags, "seed", seed))
    except ValueError as error:
        raise DatasetError(f"--pretrain-flags: {error}") from error
    minari_download = any(f in flags for f in ("--minari-download", "--minari_download"))
    dataset_path = _flag_value(flags, "dataset-path", None)
    return data_identity(env_id, dataset_path, minari_download, generated_steps, data_seed)


REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The files whose code decides what a pretraining produces: the script, the model, the data it reads, the environment
# it evaluates in. An edit to any of them (a fixed initialisation, say) must not reuse a model the old code trained.
PRETRAINING_SOURCES = ("pretrain_dt.py", "common/model.py", "common/datasets.py", "common/envs.py")


def pretraining_code_identity(root: Optional[str] = None) -> str:
    """A hash of PRETRAINING_SOURCES' contents under ``root`` (default: this checkout). Byte for byte: even a
    comment edit gets a new pretraining, the cheap side of the trade against silently reusing a model trained by
    code that has since changed."""
    digest = hashlib.sha1()
    for name in PRETRAINING_SOURCES:
        with open(os.path.join(root or REPO_ROOT, name), "rb") as f:
            digest.update(name.encode() + b"\0" + f.read() + b"\0")
    return digest.hexdigest()[:12]


def pretrained_cache_dir(env_id: str, seed: int, pretrain_flags: str) -> tuple[list[str], str, str]:
    """(the flags split as a shell would, the cache folder of that pretraining, the data identity in its key).

    The key hashes (dataset, seed, the flags re-joined with ``shlex.join``, so quoting does not matter,
    ``pretraining_data_identity`` and ``pretraining_code_identity``). A DatasetError for flags with an unclosed
    quote or no data to train on.
    """
    try:
        flags = shlex.split(pretrain_flags)
    except ValueError as error:  # an unclosed quote
        raise DatasetError(f"--pretrain-flags {pretrain_flags!r}: {error}") from error
    identity = pretraining_data_identity(env_id, seed, flags)
    code = pretraining_code_identity()
    key = hashlib.sha1(f"{env_id} {seed} {shlex.join(flags)} {identity} {code}".encode()).hexdigest()[:10]
    return flags, os.path.join(puredt_cache_root(), "pretrained", f"{env_id}__seed{seed}__{key}"), identity


def _cached_checkpoint_state(path: str) -> str:
    """'missing', 'unfinished' (an interrupted pretraining: resume it), 'non-finite' or 'finished'."""
    if not os.path.exists(path):
        return "missing"
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if checkpoint_problem({"model_state": ckpt["model_state"]}) is not None:
        return "non-finite"  # written by a version whose save_checkpoint did not yet refuse NaN
    return "finished" if ckpt.get("finished") else "unfinished"


@contextlib.contextmanager
def _one_pretraining_at_a_time(run_dir: str):
    """Hold an flock on ``<run_dir>.lock``, beside the cache entry: two finetuning scripts started on the same
    pretraining (a sweep's seeds of grpo_dt.py and ppo_dt.py) would otherwise both pretrain into one folder, the
    second refused by its lock and its failure deleting the first's. The second waits and uses the first's."""
    os.makedirs(os.path.dirname(run_dir), exist_ok=True)
    fd = os.open(f"{run_dir}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another process's pretraining in {run_dir}")
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def pretrained_checkpoint(env_id: str, seed: int, pretrain_flags: str = "", pretrained_path: Optional[str] = None,
                          cuda: bool = True) -> str:  # fmt: skip
    """The checkpoint a finetuning script starts from: ``pretrained_path``, or pretrain_dt.py's result.

    Without a path, ``pretrain_dt.py`` runs (as a subprocess, with ``pretrain_flags`` split as a shell would, so
    quoted paths work) and its checkpoint is cached under ``<PureDT cache>/pretrained/``, keyed by (dataset, seed,
    flags, the identity of the data it reads: ``common.datasets.data_identity``, and a hash of the pretraining's
    code: ``pretraining_code_identity``). A fixed or replaced dataset file, or an edited model, therefore gets a
    new pretraining, never the old model. The key is shared by every finetuning script, so they
    reuse each other's pretraining. An interrupted pretraining (its checkpoint not finished) resumes; a pretraining
    that failed (non-zero exit, e.g. a non-finite loss) is removed from the cache, and a cached checkpoint with
    non-finite weights is discarded. A missing path or unusable flags raise DatasetError (a one-line user error).
    """
    if pretrained_path is not None:
        if not os.path.exists(pretrained_path):
            raise DatasetError(f"--pretrained-path {pretrained_path} does not exist")
        return pretrained_path
    flags, run_dir, identity = pretrained_cache_dir(env_id, seed, pretrain_flags)
    with _one_pretraining_at_a_time(run_dir):  # another process's pretraining of this entry: wait, then use it
        path = os.path.join(run_dir, "checkpoint.pt")
        state = _cached_checkpoint_state(path)
        if state == "finished":
            print(f"using cached pretrained checkpoint {path} (data: {identity})")
            return path
        if state == "non-finite":
            print(f"discarding cached pretrained checkpoint {path}: its weights are not finite")
            shutil.rmtree(run_dir)
        print(f"no --pretrained-path: pretraining first with pretrain_dt.py (cached in {run_dir}; data: {identity})")
        script = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "pretrain_dt.py")
        cmd = [sys.executable, script, "--env-id", env_id, "--seed", str(seed), "--run-dir", run_dir, "--resume"]
        cmd += flags + ([] if cuda else ["--no-cuda"])
        if subprocess.run(cmd).returncode != 0 or _cached_checkpoint_state(path) != "finished":
            shutil.rmtree(run_dir, ignore_errors=True)  # never cache a failed run
            sys.exit("error: pretraining failed (see its output above); nothing was cached")
        return path
