"""--capture-video: the recorded episode is the scripts' evaluation episode, rendered offscreen into a GIF."""

import ctypes.util
import os

import imageio.v3 as iio
import numpy as np
import pytest
import torch

import grpo_dt
from common.model import DecisionTransformer, DTConfig
from common.video import FRAME_SKIP, record_episode

if os.environ.get("MUJOCO_GL", "egl") == "egl" and ctypes.util.find_library("EGL") is None:
    # The one skip left in the suite: libEGL is a system library (Debian: libegl1 libegl-mesa0 libgl1-mesa-dri),
    # which pip cannot install. .ci/run installs it where it may (root with apt-get); README's video section says so.
    pytest.skip("offscreen rendering needs the system's libEGL (apt install libegl1 libegl-mesa0 libgl1-mesa-dri), "
                "which this machine lacks", allow_module_level=True)  # fmt: skip


def small_policy(seed: int, context: int) -> DecisionTransformer:
    torch.manual_seed(seed)
    cfg = DTConfig(11, 3, hidden_size=16, n_layer=1, n_head=1, dropout=0.0, max_length=context)
    return DecisionTransformer(cfg).eval()


@pytest.mark.parametrize("context", [1, 4])
def test_the_video_is_the_first_evaluation_episode(tmp_path, context):
    """Same policy, RTG, context and seed as grpo_dt.evaluate's first episode: the same return and length,
    and the GIF holds the first frame plus one per FRAME_SKIP steps (and the last one)."""
    model = small_policy(3, context)
    mean, std = np.linspace(-0.5, 0.5, 11).astype(np.float32), np.linspace(0.5, 2.0, 11).astype(np.float32)
    returns, steps = grpo_dt.evaluate(model, "hopper-medium-v2", 1, 3600.0, context, mean, std, 1e-3, 10_007,
                                      "cpu", False)  # fmt: skip
    path = str(tmp_path / "videos" / "final.gif")
    video = record_episode(model, "hopper-medium-v2", path, 3600.0, context, mean, std, 1e-3, 10_007, "cpu")
    assert video["length"] == steps and video["return"] == pytest.approx(float(returns[0]), rel=1e-9, abs=1e-9)
    frames = iio.imread(path, index=None)
    expected = 1 + steps // FRAME_SKIP + (steps % FRAME_SKIP != 0)
    assert frames.shape == (expected, 240, 240, 3) == (video["frames"], 240, 240, 3)
    assert frames[0].std() > 5 and np.abs(frames[-1].astype(int) - frames[0]).mean() > 0.5  # a scene that moves


def test_another_target_return_is_another_episode(tmp_path):
    """The RTG token reaches the recorded policy (a video of the wrong conditioning would not differ)."""
    model = small_policy(5, 1)
    with torch.no_grad():
        model.embed_return.weight.mul_(50.0)  # make the RTG token matter at init
    mean, std = np.zeros(11, np.float32), np.ones(11, np.float32)
    a = record_episode(model, "hopper-medium-v2", str(tmp_path / "a.gif"), 100.0, 1, mean, std, 1e-3, 3, "cpu")
    b = record_episode(model, "hopper-medium-v2", str(tmp_path / "b.gif"), 9000.0, 1, mean, std, 1e-3, 3, "cpu")
    assert a["return"] != b["return"] and os.path.getsize(tmp_path / "a.gif") > 1000
