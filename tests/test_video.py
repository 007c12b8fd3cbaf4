"""--capture-video: the recorded episode is the scripts' evaluation episode, rendered offscreen into a GIF."""

import ctypes.util
import os
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from helpers import ROOT

import grpo_dt
from common.checkpoint import load_checkpoint, save_checkpoint
from common.envs import make_env
from common.model import DecisionTransformer, DTConfig
from common.video import FRAME_SKIP, LABEL_HEIGHT, record_episode, side_by_side
from common.video import Args as VideoArgs
from common.video import main as video_main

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


def test_side_by_side_holds_a_finished_clip_darkened_and_labels_each(tmp_path):
    red = [np.full((10, 12, 3), (200, 0, 0), np.uint8)] * 3
    blue = [np.full((10, 12, 3), (0, 0, 200), np.uint8) + i for i in range(5)]
    out = side_by_side([red, blue], ["pretrained DT", "GRPO-DT"])
    assert len(out) == 5 and out[0].shape == (10 + LABEL_HEIGHT, 24, 3)
    body = [frame[LABEL_HEIGHT:] for frame in out]
    assert (body[2][:, :12] == (200, 0, 0)).all() and (body[4][:, :12] == (100, 0, 0)).all()  # ended: held, darker
    assert all((body[i][:, 12:] == blue[i]).all() for i in range(5))  # the longer clip plays on, frame by frame
    left, right = out[0][:LABEL_HEIGHT, :12], out[0][:LABEL_HEIGHT, 12:]
    assert (left < 128).any() and (right < 128).any() and not np.array_equal(left, right)  # two captions, drawn
    with pytest.raises(ValueError, match="one label per clip"):
        side_by_side([red, blue], ["only one"])


def test_side_by_side_gif_of_two_checkpoints_shows_their_evaluation_episodes(tmp_path, tiny_checkpoint):
    other = str(tmp_path / "other.pt")
    model, ck = load_checkpoint(tiny_checkpoint)
    torch.manual_seed(7)
    policy = DecisionTransformer(model.cfg)  # another policy, the same statistics
    save_checkpoint(other, policy, **{k: ck[k] for k in ("state_mean", "state_std", "rtg_scale", "eval_rtg",
                                                         "eval_context", "dataset")})  # fmt: skip
    out = str(tmp_path / "side.gif")
    episodes = video_main(VideoArgs((tiny_checkpoint, other), ("DT", "finetuned"), out, seed=10_007, max_steps=30))
    for episode, path in zip(episodes, (tiny_checkpoint, other)):  # each panel is that checkpoint's own episode
        m, c = load_checkpoint(path)
        alone = record_episode(m, "hopper-random-v2", str(tmp_path / "alone.gif"), 3600, 1, c["state_mean"],
                               c["state_std"], 1e-3, 10_007, "cpu", max_steps=30)  # fmt: skip
        assert (episode["return"], episode["length"]) == (alone["return"], alone["length"])
    assert episodes[0]["return"] != episodes[1]["return"]
    frames = iio.imread(out, index=None)
    longest = max(e["length"] for e in episodes)  # 30 steps, cut there: the first frame and every FRAME_SKIP-th
    assert longest == 30 and frames.shape == (1 + 30 // FRAME_SKIP, 240 + LABEL_HEIGHT, 480, 3)
    # a user mistake: one line, nothing written
    refused = subprocess.run([sys.executable, "-m", "common.video", "--checkpoints", tiny_checkpoint, other,
                              "--labels", "one", "--out", str(tmp_path / "no.gif")], cwd=ROOT, capture_output=True,
                             text=True)  # fmt: skip
    assert refused.returncode != 0 and refused.stderr.strip() == "error: --labels: 1 labels for 2 checkpoints"
    assert not (tmp_path / "no.gif").exists()


def hopper_pixels(frame: np.ndarray) -> int:
    """How many pixels show the hopper's brown body (the floor is grey-green and white, the sky blue-grey)."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r > g + 15) & (g > b + 5)).sum())


def test_the_camera_follows_the_hopper_that_moved_away(monkeypatch):
    """A policy that hops forward stays in the picture: the same body 10 m further on fills about as many pixels
    as at the start. (gymnasium's default free camera stays at the start, and the body leaves it after 2 m.)"""
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))  # as common.video renders
    env = make_env("hopper-medium-v2", render_mode="rgb_array")
    env.reset(seed=0)
    at_start = hopper_pixels(env.render())
    sim = env.unwrapped
    qpos = sim.data.qpos.copy()
    qpos[0] += 10.0  # the root's x: the whole body 10 m forward, pose unchanged
    sim.set_state(qpos, sim.data.qvel.copy())
    further = hopper_pixels(env.render())
    env.close()
    assert at_start > 500 and further > 0.8 * at_start, (at_start, further)
