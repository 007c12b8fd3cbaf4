"""Fixtures shared by the end-to-end tests (shared flags and the run helper: tests/helpers.py)."""

import numpy as np
import pytest
import torch

from common.checkpoint import save_checkpoint
from common.model import DecisionTransformer, DTConfig


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """A tiny untrained hopper DT saved as pretrain_dt.py saves it, for fast end-to-end runs."""
    torch.manual_seed(0)
    cfg = DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.1, max_length=5, init_temperature=0.1)
    path = str(tmp_path / "pre.pt")
    save_checkpoint(path, DecisionTransformer(cfg), state_mean=np.zeros(11, np.float32),
                    state_std=np.ones(11, np.float32), rtg_scale=1e-3, eval_rtg=3600, eval_context=1,
                    dataset="hopper-random-v2", dataset_source="test", finished=True)  # fmt: skip
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One PUREDT_CACHE_DIR for a test module (its generated data made once), never the user's."""
    return tmp_path_factory.mktemp("puredt_cache")
