"""Run directories and argument checks, the same in every script.

A run directory (``--run-dir``) holds what a script writes: ``config.json`` (the resolved
arguments the run uses), ``metrics.jsonl`` and ``checkpoint.pt``; ``Run`` writes the last two (and
wandb) the same way in every script's loop. The rules, checked before any work so that a mistake
costs nothing and deletes nothing:

- a new run refuses a directory that already holds a run: pass ``--resume`` to continue it, another
  ``--run-dir``, or ``--overwrite``, which deletes exactly those files (and says so);
- ``--resume`` continues from the checkpoint; where there is none yet (a new directory, or a run
  stopped before its first checkpoint) it says so and starts the run from the beginning there;
- ``--resume`` with algorithm flags that differ from the run's ``config.json`` is refused, naming
  them; only bookkeeping (``MAY_CHANGE``) and learning rates may change, and a changed learning rate
  is applied to the restored optimiser (``apply_learning_rate``), not overridden by its saved state.

``check_args`` turns each nonsense value into one line of a ``UserError``; the scripts catch it and
exit non-zero with that message and no traceback.

``prepare_run_dir`` also makes the run directory its process's, for the run's life:

- it creates the directory (a path under a file, or one this user cannot write, is one line, before
  minutes of data loading or pretraining);
- it locks ``run.lock`` there with ``fcntl.flock``: a second process on the same directory refuses
  with one line, naming the first one's pid. The kernel releases the lock at any exit, kill -9
  included, so a killed run can be resumed at once; the file is not a run file (``--overwrite``
  leaves it, the "holds a run" check ignores it) and is removed at a normal exit;
- ``--resume`` refuses a run another script made (``config.json``'s ``script``, written by
  ``write_config``), naming that script, before anything is read or written;
- Ctrl-C ends in one line saying where the run stands and how to resume it (``KeyboardInterrupt``
  is handled by a ``sys.excepthook``, so the process still dies by SIGINT: exit status 130 in a shell).
"""

from __future__ import annotations

import atexit
import contextlib
import errno
import fcntl
import json
import os
import signal
import sys
import uuid
from dataclasses import asdict
from typing import Iterable, Optional

import torch

from common.checkpoint import checkpoint_problem, last_saved, save_checkpoint

RUN_FILES = ("config.json", "metrics.jsonl", "checkpoint.pt", "checkpoint.pt.tmp")
"""What a script writes into its run directory; ``--overwrite`` deletes these and nothing else."""
MAY_CHANGE = frozenset(
    {"iterations", "num_updates", "save_every", "eval_every", "log_every", "track", "wandb_project_name",
     "wandb_entity", "run_dir", "resume", "overwrite", "exp_name", "cuda", "num_workers", "download"}
)  # fmt: skip
"""Fields a resumed run may change: length, save/eval/log frequency, tracking, where it runs, and whether the
dataset is fetched first (--download puts the same file where the loader looks: the data does not change)."""
LEARNING_RATES = frozenset({"learning_rate", "kappa_lr", "temperature_lr", "value_learning_rate", "critic_lr"})
"""Fields a resumed run may change too: each script re-applies them to its restored optimisers."""
OTHER_SCRIPT_FLAGS = 3
"""A config.json without ``script`` is another script's when each side has this many flags the other lacks (a
script's own older runs differ by a flag or two added since; two scripts differ by 6 or more each way: ppo_dt.py
and grpo_dt.py by 7 and 17, pretrain_dt.py and odt_td3.py, the closest pair, by 6 and 21)."""
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOCK_FILE = "run.lock"
"""The file in a run directory that ``prepare_run_dir`` locks for the run's life (it holds the owner's pid)."""
COUNTERS = (("iteration", 0), ("update", 1))
"""The loop counters a Ctrl-C line reports, as the scripts' ``__main__`` names them, with what makes each the
number of the step in progress (pretrain_dt.py's ``update`` counts from 0, the others' ``iteration`` from 1)."""

_held_locks: dict[str, int] = {}  # run dir -> its open, locked LOCK_FILE: never closed, held until the process ends
_run_dir = None  # the run directory this process prepared, for the Ctrl-C line


class UserError(Exception):
    """A user mistake in the arguments or the run directory; the message is one line per problem."""


def flag(name: str) -> str:
    """The command-line spelling of an Args field: learning_rate -> --learning-rate."""
    return "--" + name.replace("_", "-")


def check_args(args, positive: Iterable[str] = (), non_negative: Iterable[str] = (),
               unit_open: Iterable[str] = (), unit_half_open: Iterable[str] = (), unit_closed: Iterable[str] = (),
               group: Iterable[str] = (), multiple_of: Iterable[tuple[str, str]] = ()) -> None:  # fmt: skip
    """Raise UserError with one line per field outside its range; fields left None (unset presets) pass.

    positive: > 0 (counts, sizes, lengths, frequencies, learning rates); non_negative: >= 0;
    unit_open: in (0, 1) (clip epsilon); unit_half_open: in (0, 1] (discounts, Polyak tau);
    unit_closed: in [0, 1] (GAE lambda); group: >= 2 (a one-member group has no standard deviation);
    multiple_of: (a, b) pairs where a must be a multiple of b (the width of the DT's heads: hidden_size / n_head).
    """
    rules = [
        (positive, lambda v: v > 0, "must be positive"),
        (non_negative, lambda v: v >= 0, "must be >= 0"),
        (unit_open, lambda v: 0 < v < 1, "must be in (0, 1)"),
        (unit_half_open, lambda v: 0 < v <= 1, "must be in (0, 1]"),
        (unit_closed, lambda v: 0 <= v <= 1, "must be in [0, 1]"),
        (group, lambda v: v >= 2, "must be at least 2 (one member has no group standard deviation)"),
    ]
    problems = []
    for names, ok, rule in rules:
        for name in names:
            value = getattr(args, name)
            if value is not None and not ok(value):  # NaN fails every comparison, so it is rejected too
                problems.append(f"{flag(name)} {rule}, got {value}")
    for a, b in multiple_of:
        value, divisor = getattr(args, a), getattr(args, b)
        if value is not None and divisor is not None and value > 0 and divisor > 0 and value % divisor:
            problems.append(f"{flag(a)} {value} must be a multiple of {flag(b)} {divisor} "
                            f"(each attention head gets {flag(a)} / {flag(b)} dimensions)")  # fmt: skip
    if problems:
        raise UserError("\n".join(problems))


def script_name() -> str:
    """The file name of the running script (``grpo_dt.py``): what ``config.json`` records as ``script``."""
    return os.path.basename(getattr(sys.modules.get("__main__"), "__file__", None) or "python")


def prepare_run_dir(args, may_change: Iterable[str] = (), runtime: Iterable[str] = (),
                    script: Optional[str] = None) -> Optional[str]:  # fmt: skip
    """Check ``args.run_dir`` before any work, create and lock it; returns the checkpoint to resume from, or None.

    ``may_change``: this script's fields a resume may change beyond MAY_CHANGE and LEARNING_RATES;
    ``runtime``: fields filled after this check (from the data or the pretrained checkpoint), not compared;
    ``script``: the running script's file name (default: ``script_name()``).
    With ``--overwrite`` the run files are deleted here, after every check passed and the lock is held.
    The checks run again once the lock is held: what they saw cannot have been another process's run in the making.
    """
    if args.resume and getattr(args, "overwrite", False):
        raise UserError("--resume continues the run in --run-dir and --overwrite deletes it: pass one of them")
    script = script or script_name()
    ignored = MAY_CHANGE | LEARNING_RATES | set(may_change) | set(runtime)
    _check_run_dir(args, script, ignored)
    lock_run_dir(args.run_dir)
    existing, checkpoint = _check_run_dir(args, script, ignored)
    if args.resume:
        if checkpoint is None:
            print(f"--resume: no checkpoint in {args.run_dir} yet, so the run starts from the beginning there")
        return checkpoint
    for name in existing:
        os.remove(os.path.join(args.run_dir, name))
        print(f"--overwrite: deleted {os.path.join(args.run_dir, name)}")
    return None


def _check_run_dir(args, script: str, ignored: set) -> tuple[list[str], Optional[str]]:
    """prepare_run_dir's refusals, which read and write nothing: (the run files there, the checkpoint to resume)."""
    run_dir = args.run_dir
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise UserError(f"--run-dir {run_dir} is a file, not a directory")
    _check_not_in_use(run_dir)
    existing = [name for name in RUN_FILES if os.path.exists(os.path.join(run_dir, name))]
    checkpoint = os.path.join(run_dir, "checkpoint.pt")
    if args.resume:
        check_same_script(run_dir, script, asdict(args))
        check_same_config(run_dir, asdict(args), ignored)
        return existing, checkpoint if os.path.exists(checkpoint) else None
    if existing and not getattr(args, "overwrite", False):
        raise UserError(
            f"--run-dir {run_dir} already holds a run ({', '.join(existing)}): pass --resume to continue it, "
            f"another --run-dir, or --overwrite to delete those files"
        )
    return existing, None


def lock_run_dir(run_dir: str) -> None:
    """Create ``run_dir`` and lock its LOCK_FILE for this process's life; UserError if either is impossible.

    The lock is ``fcntl.flock`` on an open file: the kernel drops it when the process ends, however it ends. At a
    normal exit (sys.exit and Ctrl-C included) the lock file is removed, and the directory too if this process
    created it and left nothing in it (a run refused during its setup leaves no trace). A process that locked the
    file just as it was removed sees that it holds a file no longer there, and locks the new one.
    """
    global _run_dir
    key = os.path.realpath(run_dir)
    if key in _held_locks:  # this process holds it already (prepare_run_dir called twice)
        return
    created = not os.path.isdir(run_dir)
    path = os.path.join(run_dir, LOCK_FILE)
    while True:
        try:
            os.makedirs(run_dir, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise UserError(f"--run-dir {run_dir} cannot be used: {_why(run_dir, e)}") from None
        _lock_or_refuse(fd, run_dir)
        try:
            if os.stat(path).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # the file was removed after we opened it: lock the one there now
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held_locks[key] = fd
    _run_dir = run_dir
    atexit.register(_release, run_dir, created)
    if sys.excepthook is sys.__excepthook__:
        sys.excepthook = _interrupted


def _lock_or_refuse(fd: int, run_dir: str, mode: int = fcntl.LOCK_EX) -> None:
    """flock ``fd`` (run_dir's LOCK_FILE, open), or close it and raise UserError naming the process holding it."""
    try:
        fcntl.flock(fd, mode | fcntl.LOCK_NB)
    except BlockingIOError:
        owner = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise UserError(f"--run-dir {run_dir} is in use by another process (pid {owner}, which holds the lock on "
                        f"{LOCK_FILE} there): wait for it to end, or pass another --run-dir") from None  # fmt: skip


def _check_not_in_use(run_dir: str) -> None:
    """UserError if another process holds run_dir's lock; reads only (a read-only fd can be flocked), creates nothing.

    Checked first, so that a second process says the directory is in use, not what the first has written so far."""
    try:
        fd = os.open(os.path.join(run_dir, LOCK_FILE), os.O_RDONLY)
    except OSError:
        return  # no lock file (or none readable): nobody holds it; lock_run_dir decides
    if os.path.realpath(run_dir) in _held_locks:  # this process's own
        os.close(fd)
        return
    _lock_or_refuse(fd, run_dir, fcntl.LOCK_SH)  # shared: two processes probing at once do not refuse each other
    os.close(fd)  # closing drops the probe's lock


def _release(run_dir: str, created: bool) -> None:
    """At exit: remove the lock file (still locked, so no other process is between its open and its check), then
    the directory if this process created it and nothing is in it."""
    with contextlib.suppress(OSError):
        os.remove(os.path.join(run_dir, LOCK_FILE))
        if created:
            os.rmdir(run_dir)  # only if empty: fails (suppressed) once the run has written anything


def _why(path: str, error: OSError) -> str:
    """Why ``path`` cannot be created: the ancestor that is a file, else the system's reason."""
    if error.errno == errno.ENOTDIR:
        parent = os.path.dirname(os.path.abspath(path))
        while parent and not os.path.exists(parent):
            parent = os.path.dirname(parent)
        if os.path.isfile(parent):
            return f"{parent} is a file, not a directory"
    return f"{error.strerror} ({error.filename or path})"


def _interrupted(exc_type, exc, tb) -> None:
    """sys.excepthook: a KeyboardInterrupt (Ctrl-C) becomes one line saying where to resume; the rest as usual.

    The step in progress is the ``__main__`` module's loop counter (COUNTERS); the last checkpoint is the one this
    process saved last, else the one on disk. Python still ends the process by SIGINT after this hook.
    """
    if not issubclass(exc_type, KeyboardInterrupt) or _run_dir is None:
        return sys.__excepthook__(exc_type, exc, tb)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not interrupt this line
    print(interrupted_line(_run_dir, vars(sys.modules["__main__"])), file=sys.stderr)


def interrupted_line(run_dir: str, counters: dict) -> str:
    """The Ctrl-C line: the step in progress (from ``counters``), the last checkpoint and the command to resume."""
    at = next((f"{name} {counters[name] + offset}" for name, offset in COUNTERS
               if isinstance(counters.get(name), int)), None)  # fmt: skip
    where = f"interrupted at {at}" if at else "interrupted before the first iteration"
    checkpoint = os.path.join(run_dir, "checkpoint.pt")
    saved = last_saved(checkpoint)
    if saved is None and os.path.exists(checkpoint):
        try:
            ck = torch.load(checkpoint, map_location="cpu", weights_only=False)
            saved = next((f"{name} {ck[name]}" for name, _ in COUNTERS if name in ck), "?")
        except Exception:  # an unreadable checkpoint: --resume will say so itself
            saved = "unreadable"
    if saved is None:
        return f"error: {where}, before the run's first checkpoint; --resume --run-dir {run_dir} starts it again"
    return f"error: {where}; resume with --resume --run-dir {run_dir} (last checkpoint: {saved})"


def write_config(args, script: Optional[str] = None) -> None:
    """Write ``args`` (the resolved configuration) to run_dir/config.json, with the ``script`` that runs it first.

    ``--resume`` refuses a run whose ``script`` is another one (``check_same_script``).
    """
    with open(os.path.join(args.run_dir, "config.json"), "w") as f:
        json.dump({"script": script or script_name(), **asdict(args)}, f, indent=1)


class Run:
    """One run's bookkeeping in its directory, the same in every script's ``__main__``.

    ``start`` resumes from ``checkpoint.pt`` (the RNG states restored, ``metrics.jsonl`` cut to the rows the
    checkpoint covers) or starts afresh (an old ``metrics.jsonl`` removed), then opens wandb with ``--track``;
    ``log`` appends a row to ``metrics.jsonl`` and to wandb; ``save`` writes the checkpoint (``save_checkpoint``
    refuses NaN and inf, so the last good one stays); ``finish`` closes wandb. Made after ``prepare_run_dir``
    has checked and locked the directory.

    ``counter``: the loop counter that numbers rows and checkpoints ("iteration"; pretrain_dt.py counts "update").
    With ``--track`` a new run draws a wandb run id and keeps it in ``wandb_id`` in the run directory; a resumed run
    reads it back, so its rows continue the same wandb run (as they continue the same ``metrics.jsonl``).
    """

    def __init__(self, args, counter: str = "iteration"):
        self.args, self.counter = args, counter
        self.wandb_id_file = os.path.join(args.run_dir, "wandb_id")
        self.checkpoint = os.path.join(args.run_dir, "checkpoint.pt")
        self.metrics = os.path.join(args.run_dir, "metrics.jsonl")
        self.rng = None  # the script's numpy Generator, given to start: saved with every checkpoint
        self.wandb = None  # the wandb module once start opened a run (--track); nothing imports it otherwise
        os.makedirs(args.run_dir, exist_ok=True)

    def start(self, rng, device) -> tuple[int, Optional[dict]]:
        """(the counter to continue from, the checkpoint to restore the rest from; None and 0 for a new run).

        On resume ``rng`` and torch's global generator get the checkpoint's states back, and the rows logged after
        the checkpoint (work it does not hold, done again now) are dropped from ``metrics.jsonl``.
        """
        self.rng, ckpt, start = rng, None, 0
        if self.args.resume and os.path.exists(self.checkpoint):
            ckpt = torch.load(self.checkpoint, map_location=device, weights_only=False)
            rng.bit_generator.state = ckpt["numpy_rng"]
            torch.set_rng_state(ckpt["torch_rng"])
            start = ckpt[self.counter]
            print(f"resumed from {self.checkpoint} at {self.counter} {start}")
            if os.path.exists(self.metrics):
                with open(self.metrics) as f:
                    kept = [line for line in f if json.loads(line)[self.counter] <= start]
                with open(self.metrics, "w") as f:
                    f.writelines(kept)
        elif os.path.exists(self.metrics):
            os.remove(self.metrics)
        if self.args.track:
            import wandb

            if ckpt is not None and os.path.exists(self.wandb_id_file):
                with open(self.wandb_id_file) as f:
                    run_id = f.read().strip()
            else:  # a new run: a new wandb run (a uuid's 12 hex digits, wandb's id alphabet)
                run_id = uuid.uuid4().hex[:12]
                with open(self.wandb_id_file, "w") as f:
                    f.write(run_id + "\n")
            wandb.init(project=self.args.wandb_project_name, entity=self.args.wandb_entity, config=asdict(self.args),
                       name=os.path.basename(self.args.run_dir), id=run_id, resume="allow",
                       dir=self.args.run_dir)  # fmt: skip
            self.wandb = wandb
        return start, ckpt

    def rows(self) -> list[dict]:
        """The rows in ``metrics.jsonl`` so far (after ``start``: those of this run's history it continues)."""
        if not os.path.exists(self.metrics):
            return []
        with open(self.metrics) as f:
            return [json.loads(line) for line in f]

    def log(self, row: dict) -> None:
        """Append ``row`` (numbered by its ``counter`` entry) to ``metrics.jsonl``, and to wandb with ``--track``."""
        with open(self.metrics, "a") as f:
            f.write(json.dumps(row) + "\n")
        if self.wandb is not None:
            self.wandb.log(row, step=row[self.counter])

    def save(self, count: int, model, **state) -> None:
        """Write ``checkpoint.pt``: the model, ``state`` (what this script resumes from), the run's arguments, the
        ``counter`` at ``count`` and both RNG states. Refuses non-finite values and leaves the file on disk as it
        was (``NonFiniteError``); a failed write ends the run in one line (``SaveError``)."""
        save_checkpoint(self.checkpoint, model, **state, args=asdict(self.args), **{self.counter: count},
                        numpy_rng=self.rng.bit_generator.state, torch_rng=torch.get_rng_state())  # fmt: skip

    def finish(self) -> None:
        """Close the wandb run, if ``start`` opened one."""
        if self.wandb is not None:
            self.wandb.finish()


def check_same_script(run_dir: str, script: str, config: dict) -> None:
    """A resume must run the script that made the run: UserError naming it, before anything is read or written.

    config.json records ``script`` since it was added; an older run is judged by its flags: a config with several
    flags this script does not take (and lacking several it takes) is another script's, named by its exp_name.
    """
    config_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(config_path):
        return
    try:
        with open(config_path) as f:
            saved = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return  # check_same_config says so
    if not isinstance(saved, dict):
        return
    made_by, why = saved.get("script"), "its config.json says so"
    if made_by is None:
        theirs, ours = set(saved) - set(config), set(config) - set(saved)
        if len(theirs) < OTHER_SCRIPT_FLAGS or len(ours) < OTHER_SCRIPT_FLAGS:
            return  # this script's run, from before a flag or two were added or renamed
        guess = f"{saved.get('exp_name')}.py"
        made_by = guess if os.path.isfile(os.path.join(REPO_ROOT, guess)) else "another script"
        why = f"by its exp_name; it has {', '.join(flag(k) for k in sorted(theirs)[:3])}, which {script} does not take"
    if made_by != script:
        raise UserError(f"--resume: {run_dir} holds a run of {made_by}, not of {script} ({why}): resume it with "
                        f"{made_by}, or pass another --run-dir; nothing was changed")  # fmt: skip


def check_same_config(run_dir: str, config: dict, may_change: Iterable[str]) -> None:
    """A resume must run the same algorithm: UserError naming every field that differs from config.json.

    Falls back to the checkpoint's saved ``args`` where a run has no config.json. Nothing to compare
    (a new directory): passes. Values are compared as config.json stores them (JSON: a tuple is a list).
    """
    saved = None
    config_path, checkpoint = os.path.join(run_dir, "config.json"), os.path.join(run_dir, "checkpoint.pt")
    if os.path.exists(config_path):
        with open(config_path) as f:
            try:
                saved = json.load(f)
            except json.JSONDecodeError as e:
                raise UserError(f"{config_path} is not valid JSON ({e}): fix or remove it to resume") from None
    elif os.path.exists(checkpoint):
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False).get("args")
    if saved is None:
        return
    config = json.loads(json.dumps(config))  # as config.json would hold it
    # Fields on one side only (a flag added to the script since the run started) cannot be compared.
    keys = sorted((set(saved) & set(config)) - set(may_change))
    differ = [key for key in keys if saved.get(key) != config.get(key)]
    if differ:
        changes = ", ".join(f"{flag(k)} {saved.get(k)!r} -> {config.get(k)!r}" for k in differ)
        raise UserError(f"--resume with flags that differ from the run's {config_path}: {changes} "
                        "(pass them as the run had them, or start a new --run-dir)")  # fmt: skip


def apply_learning_rate(optimizer: torch.optim.Optimizer, lr: float, scheduler=None) -> None:
    """Set ``lr`` on an optimiser restored by ``load_state_dict`` (which brings back the saved rate).

    With a LambdaLR ``scheduler`` (warmup), ``lr`` is its base rate and the factor at its restored step
    applies; written as LambdaLR computes it, so an unchanged rate gives the same float (exact resume).
    """
    if scheduler is not None:
        scheduler.base_lrs = [lr] * len(optimizer.param_groups)
        factors = [f(scheduler.last_epoch) for f in scheduler.lr_lambdas]
        for group, factor in zip(optimizer.param_groups, factors):
            group["lr"] = lr * factor
        scheduler._last_lr = [group["lr"] for group in optimizer.param_groups]
        return
    for group in optimizer.param_groups:
        group["lr"] = lr


def check_checkpoint_file(path: str, what: str = "--pretrained-path", args=None,
                          from_checkpoint: Iterable[str] = ()) -> dict:  # fmt: skip
    """UserError unless ``path`` is a file torch can read holding a usable model; returns the checkpoint.

    Usable: model_config and model_state, and no ``checkpoint_problem`` (non-finite arrays, a state_std of 0).
    With ``args``, each ``from_checkpoint`` field (the model's shape, its RTG scale: what the checkpoint decides)
    that the command line sets to another value than the checkpoint's is an error naming both: the run would
    otherwise use the checkpoint's value while the user believes theirs (and config.json recorded theirs).
    """
    if not os.path.exists(path):
        raise UserError(f"{what} {path} does not exist")
    if os.path.isdir(path):
        raise UserError(f"{what} {path} is a directory, not a checkpoint file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # any unreadable file: pickle, zip and EOF errors all mean "not a checkpoint"
        raise UserError(f"{what} {path} is not a checkpoint ({type(e).__name__})") from None
    if not isinstance(ckpt, dict) or "model_config" not in ckpt or "model_state" not in ckpt:
        raise UserError(f"{what} {path} is not a PureDT checkpoint (no model_config / model_state)")
    problem = checkpoint_problem(ckpt)
    if problem is not None:
        raise UserError(f"{what} {path}: {problem}; this checkpoint cannot be used")
    given = given_flags()
    differ = [(name, getattr(args, name), checkpoint_value(ckpt, name)) for name in from_checkpoint if name in given]
    differ = [(name, mine, theirs) for name, mine, theirs in differ if mine != theirs]
    if differ:
        raise UserError("\n".join(f"{flag(name)} {mine} contradicts {what} {path}, which has {name} {theirs}: "
                                   "drop the flag (the checkpoint decides it) or pass another checkpoint"
                                   for name, mine, theirs in differ))  # fmt: skip
    return ckpt


def checkpoint_value(ckpt: dict, name: str):
    """An Args field's value in a checkpoint: ``context`` is the model's max_length, a model field its
    model_config entry, anything else (rtg_scale) the checkpoint's own entry."""
    config = ckpt["model_config"]
    if name == "context":
        return config["max_length"]
    return config[name] if name in config else ckpt.get(name)


def given_flags(argv: Optional[list[str]] = None) -> set[str]:
    """The Args fields the command line sets (``--hidden-size 128``, ``--hidden_size=128``; default sys.argv).

    A default or preset can equal what the user typed, so only the command line tells "the user asked for
    this" from "nobody said": a checkpoint may decide a field nobody set, never one the user set otherwise.
    """
    argv = sys.argv[1:] if argv is None else argv
    return {token[2:].partition("=")[0].replace("-", "_") for token in argv if token.startswith("--")}
