"""Checkpoint files: writing and reading them, a checkpoint as a policy, and the finite check that
keeps NaN and inf out of all of them.

Kept apart from ``common/model.py`` so the model file knows only torch: this module is the one
that knows about checkpoint files. It imports only ``common/model.py``; the pretraining cache, which
runs pretrain_dt.py and knows about datasets, is ``common/pretrain_cache.py``.

No NaN is ever saved: every script calls ``check_finite`` on its losses and gradient
norms before each optimizer step, on its networks after each iteration's updates and on its
evaluation returns; a non-finite value ends the run with one line naming the quantity and where,
before the next save, so the last checkpoint on disk stays the last good one. ``save_checkpoint``
checks again and refuses to write non-finite parameters; ``load_checkpoint`` refuses to load them.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import asdict
from typing import Optional

import numpy as np
import torch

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
