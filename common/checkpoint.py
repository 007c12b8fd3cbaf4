"""Checkpoint files: writing and reading them, a checkpoint as a policy, the pretraining cache, and
the finite check that keeps NaN and inf out of all of them.

Kept apart from ``common/model.py`` so the model file knows only torch: this module is the one
that knows about files, subprocesses and PureDT's cache folder.

No NaN is ever saved (issue 9): every script calls ``check_finite`` on its losses and gradient
norms before each optimizer step, on its networks after each iteration's updates and on its
evaluation returns; a non-finite value ends the run with one line naming the quantity and where,
before the next save, so the last checkpoint on disk stays the last good one. ``save_checkpoint``
checks again and refuses to write non-finite parameters; ``load_checkpoint`` refuses to load them.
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
from dataclasses import asdict
from typing import Optional

import numpy as np
import torch

from common.datasets import DEFAULT_GENERATED_STEPS, data_identity
from common.envs import DatasetError, puredt_cache_root
from common.model import ContextWindow, DecisionTransformer, DTConfig, build_model

# Checkpoint entries that hold rollout data, not parameters: they are not scanned for NaN (they are large, and what
# matters in them, the losses and scores they lead to, is checked where it is computed).
DATA_KEYS = ("replay", "sub_buffer")
# A checkpoint's counter: the finetuning scripts' iteration, pretraining's update.
PROGRESS_KEYS = ("iteration", "update")
_saved: dict[str, str] = {}  # path -> what this process last saved there (its counter), for the Ctrl-C line


class NonFiniteError(SystemExit):
    """A loss, gradient norm, score or parameter that is NaN or inf: the run stops here.

    A ``SystemExit`` on purpose: wherever a script's loop raises it, the script ends with this one
    line on stderr and exit status 1, without a traceback and without a try/except around the loop,
    and no ``except Exception`` can swallow it. Nothing is saved after it.
    """

    def __init__(self, message: str):
        super().__init__(f"error: {message}")
        self.message = message


class SaveError(SystemExit):
    """A checkpoint that could not be written (a full disk): one line on stderr and exit status 1, like
    ``NonFiniteError``, wherever a script's loop saves."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")
        self.message = message


def _first_non_finite(value, name: str) -> Optional[str]:
    """'name' (or 'name.sub.path') of the first tensor / array / float in ``value`` holding NaN or inf, else None.

    Walks dicts, lists and tuples; ``nn.Module``s by their named parameters and buffers. Integer and bool
    tensors (RNG states, masks) and other objects are skipped.
    """
    if isinstance(value, torch.nn.Module):
        value = dict(value.named_parameters()) | dict(value.named_buffers())
    if isinstance(value, torch.Tensor):
        t = value.detach()
        # The sum is finite when every value is (unless finite values overflow it: then the exact check decides);
        # it is about 10x cheaper than isfinite().all() on a paper-size model (measured, 12.6M parameters).
        finite = not t.is_floating_point() or bool(torch.isfinite(t.sum())) or bool(torch.isfinite(t).all())
        return None if finite else name
    if isinstance(value, np.ndarray | np.floating | float):
        array = np.asarray(value)
        floating = np.issubdtype(array.dtype, np.floating)
        with np.errstate(over="ignore", invalid="ignore"):
            finite = not floating or bool(np.isfinite(array.sum())) or bool(np.isfinite(array).all())
        return None if finite else name
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = _first_non_finite(item, f"{name}.{key}" if name else str(key))
        if found is not None:
            return found
    return None


def check_finite(where: str, **quantities) -> None:
    """Stop the run (``NonFiniteError``) if any quantity holds NaN or inf; ``where`` says when, e.g. "iteration 3".

    Quantities are floats, numpy arrays, tensors (any shape) or ``nn.Module``s (every parameter and
    buffer). The message names the first bad one, e.g. ``non-finite policy_loss (nan) at iteration 3,
    update 17``. One ``.item()``-sized sync per call, cheap next to an update.
    """
    for name, value in quantities.items():
        found = _first_non_finite(value, "")
        if found is None:
            continue
        what = name if not found else f"{name} '{found}'"
        size = value.numel() if isinstance(value, torch.Tensor) else np.size(value)
        if isinstance(value, torch.Tensor | np.ndarray | np.floating | float) and size == 1:
            scalar = value.detach() if isinstance(value, torch.Tensor) else value  # no autograd warning on stderr
            what += f" ({float(scalar)})"  # a scalar: show it (nan, inf or -inf)
        raise NonFiniteError(
            f"non-finite {what} at {where}; stopped without saving (the last checkpoint on disk is the last good one)"
        )


class DivergedError(NonFiniteError):
    """A run whose logged quantities are finite but far outside anything a healthy run logs: it stops here.

    A run can diverge without a NaN (a learning rate far too large: KL to the reference 1e12, entropy
    -1e6, ratio 6e7, all finite); its weights are as lost as NaN ones, so it ends the same way: one
    line, exit status 1, nothing saved after it. A subclass of ``NonFiniteError`` so that whatever
    handles one handles both.
    """


def check_diverged(where: str, **bounds: tuple) -> None:
    """Stop the run (``DivergedError``) if a logged quantity lies outside its bounds; ``where`` says when.

    Each keyword is ``name=(value, low, high)``: the run has diverged unless low <= value <= high (None: no
    bound on that side; a NaN value is outside). A ``value`` of None (e.g. no update ran this iteration) is
    skipped. The message names the first quantity outside, e.g. ``training diverged at iteration 3: kl
    1.6e+12 is above its bound 150``.
    """
    for name, (value, low, high) in bounds.items():
        if value is None:
            continue
        value = float(value)
        if value != value:
            side = "not a number"
        elif low is not None and not value >= low:
            side = f"below its bound {low:g}"
        elif high is not None and not value <= high:
            side = f"above its bound {high:g}"
        else:
            continue
        raise DivergedError(
            f"training diverged at {where}: {name} {value:.3g} is {side}; stopped without saving (the last "
            "checkpoint on disk is the last good one; a smaller learning rate may help)"
        )


def save_checkpoint(path: str, model: DecisionTransformer, **extra) -> None:
    """Write model config + weights + anything else atomically (a crash never leaves half a file).

    Refuses (``NonFiniteError``, nothing written, an existing file left as it was) when the model or any
    other saved state (optimizers, critics, statistics; not the ``DATA_KEYS`` buffers) holds NaN or inf.
    A write that fails (a full disk: torch raises OSError or RuntimeError) or is interrupted (Ctrl-C) removes
    its ``.tmp`` file, keeps the previous checkpoint, and a failure ends the run with one line (``SaveError``).
    """
    payload = {"model_config": asdict(model.cfg), "model_state": model.state_dict(), **extra}
    bad = _first_non_finite({k: v for k, v in payload.items() if k not in DATA_KEYS}, "")
    if bad is not None:
        raise NonFiniteError(f"refusing to write {path}: '{bad}' is not finite (the file on disk is left as it was)")
    tmp = f"{path}.tmp"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException as error:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if not isinstance(error, OSError | RuntimeError):
            raise  # Ctrl-C, or a bug: as it is, the tmp file gone
        reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error).strip()
        kept = "the previous checkpoint there is kept" if os.path.exists(path) else "no checkpoint was saved"
        raise SaveError(f"cannot write {path}: {reason.splitlines()[0] if reason else type(error).__name__}; "
                        f"{kept} (free some space, then --resume)") from None  # fmt: skip
    _saved[os.path.abspath(path)] = next((f"{k} {extra[k]}" for k in PROGRESS_KEYS if k in extra), "?")


def last_saved(path: str) -> Optional[str]:
    """What this process last saved to ``path`` ("iteration 5", "update 200"), or None if it saved nothing there."""
    return _saved.get(os.path.abspath(path))


def checkpoint_problem(ckpt: dict) -> Optional[str]:
    """Why a loaded checkpoint cannot be used, or None: a float array that is not finite (weights, state statistics,
    optimizer states, anything but the ``DATA_KEYS`` buffers), or a ``state_std`` entry that is not positive (states
    are divided by it: a 0 makes every input inf, then every action NaN)."""
    bad = _first_non_finite({k: v for k, v in ckpt.items() if k not in DATA_KEYS}, "")
    if bad is not None:
        return f"'{bad}' is not finite"
    if "state_std" in ckpt:
        std = np.asarray(ckpt["state_std"], dtype=np.float64).reshape(-1)
        where = np.flatnonzero(std <= 0)
        if len(where):
            return f"'state_std' is not positive at index {', '.join(map(str, where[:5]))} ({std[where[0]]})"
    return None


def load_checkpoint(path: str, device="cpu") -> tuple[DecisionTransformer, dict]:
    """Rebuild the model from a checkpoint file alone; returns (model, the whole checkpoint dict).

    Refuses (``NonFiniteError``, one line) a checkpoint with a ``checkpoint_problem``.
    """
    ckpt = torch.load(path, map_location=device, weights_only=False)
    problem = checkpoint_problem(ckpt)
    if problem is not None:
        raise NonFiniteError(f"{path}: {problem}; this checkpoint cannot be used")
    model = build_model(DTConfig(**ckpt["model_config"])).to(device)  # the backbone the file records ("dt" if none)
    model.load_state_dict(ckpt["model_state"])
    return model, ckpt


class CheckpointPolicy:
    """A pretrained DT as a single-environment policy: ``reset()``, then ``act(obs, reward)``.

    Used to generate datasets with a trained policy (``python -m common.datasets --checkpoint``).
    It conditions on the checkpoint's evaluation RTG and acts with the mean action.
    """

    def __init__(self, path: str, device="cpu", target_return: Optional[float] = None, deterministic=True):
        self.name = f"checkpoint:{path}"  # recorded in a generated dataset's metadata
        self.model, ckpt = load_checkpoint(path, device)
        self.model.eval()
        self.state_mean = np.asarray(ckpt["state_mean"], dtype=np.float32)
        self.state_std = np.asarray(ckpt["state_std"], dtype=np.float32)
        self.rtg_scale = float(ckpt["rtg_scale"])
        self.target_return = float(target_return if target_return is not None else ckpt["eval_rtg"])
        self.context = int(ckpt.get("eval_context", self.model.cfg.max_length))
        self.deterministic = deterministic
        self.window = ContextWindow(1, self.context, self.model.cfg.state_dim, self.model.cfg.act_dim, device)
        self._started = False

    def reset(self) -> None:
        self._started = False
        self._rtg = self.target_return

    def act(self, obs: np.ndarray, reward: float = 0.0) -> np.ndarray:
        s = (np.asarray(obs, dtype=np.float32) - self.state_mean) / self.state_std
        if not self._started:
            self._rtg = self.target_return
            self.window.start([0], s[None], [self._rtg * self.rtg_scale])
            self._started = True
        else:
            self._rtg -= reward
            self.window.push_step([0], s[None], [self._rtg * self.rtg_scale])
        action = self.window.act(self.model, self.deterministic)[0]
        self.window.push_action([0], action)
        return action[0].cpu().numpy()


def load_policy(checkpoint_path: str, device="cpu") -> CheckpointPolicy:
    """A checkpoint as a policy object with ``reset()`` and ``act(obs, reward)`` (dataset generation)."""
    return CheckpointPolicy(checkpoint_path, device)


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
    if _first_non_finite(ckpt["model_state"], "") is not None:
        return "non-finite"  # written before save_checkpoint refused NaN (issue 9)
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
