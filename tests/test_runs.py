"""The run bookkeeping every script's ``__main__`` goes through (``common.runs.Run``), by its contract.

A resume restores the checkpoint's RNG states and keeps exactly the metrics rows the checkpoint covers; a new run
starts with no rows; a checkpoint with NaN in it is never written over the last good one; wandb is imported and
called only with ``--track``, with each row at its counter's step. The scripts' own resume tests (kill -9 and
--resume against an uninterrupted run) check the same through the scripts.
"""

import json
import sys
import types
from dataclasses import dataclass
from typing import Optional

import numpy as np
import pytest
import torch

from common.checkpoint import NonFiniteError, last_saved
from common.model import DecisionTransformer, DTConfig
from common.runs import Run


@dataclass
class Args:
    run_dir: str
    resume: bool = False
    track: bool = False
    wandb_project_name: str = "puredt"
    wandb_entity: Optional[str] = None
    lr: float = 0.5


def tiny_model() -> DecisionTransformer:
    torch.manual_seed(0)
    return DecisionTransformer(DTConfig(3, 2, hidden_size=8, n_layer=1, n_head=1, dropout=0.0, max_length=2))


def rows_of(run: Run) -> list:
    with open(run.metrics) as f:
        return [json.loads(line) for line in f]


def first_run(run_dir, counter="iteration", save_at=2, last=4):
    """Log rows 0..last, save a checkpoint after row ``save_at``; returns (the model, the draws made after it)."""
    run = Run(Args(str(run_dir)), counter=counter)
    model = tiny_model()
    start, ckpt = run.start(np.random.default_rng(7), "cpu")
    assert (start, ckpt) == (0, None)
    after = None
    for i in range(last + 1):
        run.rng.random(3)  # the loop's work draws from the run's generator
        torch.rand(2)
        run.log({counter: i, "score": float(i) * 1.5})
        if i == save_at:
            run.save(i, model, env_steps=10 * i)
            after = (run.rng.random(4), torch.rand(3))  # what the run draws next, from the saved states
            run.rng.random(1)  # and more, so the live states differ from the saved ones
            torch.rand(1)
    return model, after


@pytest.mark.parametrize("counter", ["iteration", "update"])
def test_resume_keeps_the_rows_the_checkpoint_covers_and_restores_both_rng_states(tmp_path, counter, capsys):
    model, (numpy_next, torch_next) = first_run(tmp_path, counter, save_at=2, last=4)
    torch.manual_seed(123)  # a resumed process starts with other states
    resumed = Run(Args(str(tmp_path), resume=True), counter=counter)
    rng = np.random.default_rng(999)
    start, ckpt = resumed.start(rng, "cpu")
    assert start == 2 and ckpt[counter] == 2 and ckpt["env_steps"] == 20
    assert f"resumed from {resumed.checkpoint} at {counter} 2" in capsys.readouterr().out
    assert [r[counter] for r in rows_of(resumed)] == [0, 1, 2]  # rows 3 and 4 came after the checkpoint
    assert [r["score"] for r in resumed.rows()] == [0.0, 1.5, 3.0]
    assert rng.random(4).tolist() == numpy_next.tolist()  # the same generator object, its state restored
    assert torch.equal(torch.rand(3), torch_next)
    assert ckpt["args"]["lr"] == 0.5 and ckpt["args"]["run_dir"] == str(tmp_path)
    for name, value in model.state_dict().items():
        assert torch.equal(ckpt["model_state"][name], value), name
    resumed.log({counter: 3, "score": -1.0})  # the resumed run's rows follow the kept ones
    assert [r[counter] for r in rows_of(resumed)] == [0, 1, 2, 3] and rows_of(resumed)[-1]["score"] == -1.0


def test_a_new_run_starts_without_the_old_rows_and_a_resume_without_checkpoint_keeps_none(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 0}\n{"iteration": 1}\n')
    run = Run(Args(str(tmp_path), resume=True))  # --resume where no checkpoint was saved: a new run there
    assert run.start(np.random.default_rng(0), "cpu") == (0, None)
    assert not (tmp_path / "metrics.jsonl").exists() and run.rows() == []
    run.log({"iteration": 0, "x": 1.0})
    assert run.rows() == [{"iteration": 0, "x": 1.0}]


def test_a_non_finite_checkpoint_is_refused_and_the_last_good_one_stays(tmp_path):
    model, _ = first_run(tmp_path, save_at=2, last=2)
    run = Run(Args(str(tmp_path), resume=True))
    run.start(np.random.default_rng(0), "cpu")
    good = (tmp_path / "checkpoint.pt").read_bytes()
    with torch.no_grad():
        next(model.parameters()).view(-1)[0] = float("nan")
    with pytest.raises(NonFiniteError, match="is not finite"):
        run.save(3, model, env_steps=30)
    assert (tmp_path / "checkpoint.pt").read_bytes() == good
    assert not (tmp_path / "checkpoint.pt.tmp").exists()
    assert last_saved(run.checkpoint) == "iteration 2"  # what the Ctrl-C line reports as the last checkpoint
    with pytest.raises(NonFiniteError, match="'optimizer"):  # the rest of the state is checked too
        run.save(3, tiny_model(), optimizer={"state": {0: {"exp_avg": torch.tensor([1.0, float("inf")])}}})
    assert (tmp_path / "checkpoint.pt").read_bytes() == good


class FakeWandb(types.ModuleType):
    """Stands in for the wandb package: records init / log / finish."""

    def __init__(self):
        super().__init__("wandb")
        self.calls = []

    def init(self, **kwargs):
        self.calls.append(("init", kwargs))

    def log(self, row, step):
        self.calls.append(("log", step, dict(row)))

    def finish(self):
        self.calls.append(("finish",))


def test_wandb_is_used_only_with_track_and_logs_each_row_at_its_counter(tmp_path, monkeypatch):
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    quiet = Run(Args(str(tmp_path / "a")))
    quiet.start(np.random.default_rng(0), "cpu")
    quiet.log({"iteration": 0})
    quiet.finish()
    assert fake.calls == [] and quiet.wandb is None

    tracked = Run(Args(str(tmp_path / "b"), track=True, wandb_entity="team"), counter="update")
    tracked.start(np.random.default_rng(0), "cpu")
    tracked.log({"update": 5, "train/nll": 0.25})
    tracked.save(5, tiny_model())
    tracked.log({"update": 10, "train/nll": 0.125})
    tracked.finish()
    (_, init), *rest = fake.calls
    assert init["project"] == "puredt" and init["entity"] == "team" and init["name"] == "b"
    assert init["config"]["run_dir"] == str(tmp_path / "b") and init["dir"] == str(tmp_path / "b")
    assert rest == [("log", 5, {"update": 5, "train/nll": 0.25}), ("log", 10, {"update": 10, "train/nll": 0.125}),
                    ("finish",)]  # fmt: skip
    # a resumed run continues the same wandb run; a new run in the same directory (no --resume) gets a new one
    fake.calls.clear()
    Run(Args(str(tmp_path / "b"), track=True, resume=True), counter="update").start(np.random.default_rng(0), "cpu")
    Run(Args(str(tmp_path / "b"), track=True), counter="update").start(np.random.default_rng(0), "cpu")
    (_, resumed), (_, fresh) = fake.calls
    assert resumed["id"] == init["id"] and fresh["id"] != init["id"] and len(fresh["id"]) == 12


class RecordImports:
    """A sys.meta_path finder that records every import of wandb and makes it fail (as where wandb is missing)."""

    def __init__(self):
        self.names = []

    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] == "wandb":
            self.names.append(name)
            raise ImportError("wandb imported")
        return None


def test_without_track_wandb_is_never_imported(tmp_path, monkeypatch):
    monkeypatch.delitem(sys.modules, "wandb", raising=False)
    finder = RecordImports()
    monkeypatch.setattr(sys, "meta_path", [finder, *sys.meta_path])
    run = Run(Args(str(tmp_path / "a")))
    run.start(np.random.default_rng(0), "cpu")
    run.log({"iteration": 0})
    run.finish()
    assert finder.names == []
    with pytest.raises(ImportError, match="wandb imported"):  # the finder sees the import --track makes
        Run(Args(str(tmp_path / "b"), track=True)).start(np.random.default_rng(0), "cpu")
    assert finder.names == ["wandb"]
