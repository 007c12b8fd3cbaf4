"""--download against a local HTTP server on 127.0.0.1 (a thread, port 0) that serves a generated D4RL-layout file.

The server plays D4RL's host (PUREDT_D4RL_URL_BASE points at it) and, request by request, misbehaves as a real
network does: it cuts the connection mid-body, ignores Range requests, sends fewer bytes than its Content-Length,
answers 404, or sends an HTML page. Only the loopback address is used.
"""

import http.server
import os
import re
import subprocess
import sys
import threading

import h5py
import numpy as np
import pytest

from common.datasets import d4rl_cache_path, download_d4rl, generate_dataset, load_trajectories
from common.download import D4RL_URL_BASE, D4RL_URLS, d4rl_url
from common.envs import DATASETS, DatasetError, get_spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAME = "hopper-medium-v2"
URL_PATH = "/gym_mujoco_v2/hopper_medium-v2.hdf5"
CUT = 100_000  # bytes the server sends before it cuts the connection
HTML = b"<!DOCTYPE html><html><body><h1>Service unavailable</h1></body></html>\n"


class LoopbackServer:
    """Serves ``files`` {url path: bytes}. ``modes`` says how to answer each next request (then "ok"): "ok" (Range
    honoured with 206), "cut" (CUT bytes of the body, then the connection closes), "ignore_range" (200 and the whole
    body whatever the Range), "truncated" (a Content-Length 1000 bytes beyond the body), "html" (an HTML page,
    text/html), "html_as_data" (the same page as application/octet-stream). ``requests``: (path, Range header)."""

    def __init__(self, files: dict):
        self.files, self.modes, self.requests = files, [], []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep the test output clean
                pass

            def do_GET(self):
                outer.requests.append((self.path, self.headers.get("Range")))
                mode = outer.modes.pop(0) if outer.modes else "ok"
                body = outer.files.get(self.path)
                if body is None:
                    self.send_error(404, "Not Found")
                    return
                if mode.startswith("html"):
                    self.send_response(200)
                    self.send_header("Content-Type", "text/html; charset=utf-8" if mode == "html" else
                                     "application/octet-stream")  # fmt: skip
                    self.send_header("Content-Length", str(len(HTML)))
                    self.end_headers()
                    self.wfile.write(HTML)
                    return
                start, asked = 0, self.headers.get("Range")
                if asked and mode != "ignore_range":
                    start = int(re.fullmatch(r"bytes=(\d+)-", asked)[1])
                    if start >= len(body):  # nothing left to send (RFC 9110: 416 with the whole size)
                        self.send_response(416)
                        self.send_header("Content-Range", f"bytes */{len(body)}")
                        self.send_header("Content-Length", "0")
                        self.end_headers()
                        return
                    self.send_response(206)
                    self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
                else:
                    self.send_response(200)
                length = len(body) - start + (1000 if mode == "truncated" else 0)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(length))
                self.end_headers()
                self.wfile.write(body[start : start + CUT] if mode == "cut" else body[start:])
                self.wfile.flush()
                self.close_connection = True  # "cut" and "truncated": the client sees the end of the stream early

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture(scope="module")
def d4rl_file(tmp_path_factory):
    """A generated hopper dataset in D4RL's layout, as bytes (about 0.4 MB: several of CUT)."""
    path = str(tmp_path_factory.mktemp("served") / "hopper_medium-v2.hdf5")
    generate_dataset(NAME, path, n_steps=1500, seed=0)
    with open(path, "rb") as f:
        return f.read()


@pytest.fixture
def server(d4rl_file, tmp_path, monkeypatch):
    """The server as D4RL's host, with D4RL's cache and PureDT's caches in empty folders of this test."""
    srv = LoopbackServer({URL_PATH: d4rl_file})
    for key, value in {"PUREDT_D4RL_URL_BASE": srv.base, "D4RL_DATASET_DIR": str(tmp_path / "d4rl"),
                       "PUREDT_CACHE_DIR": str(tmp_path / "cache"), "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
                       "no_proxy": "*", "NO_PROXY": "*"}.items():  # fmt: skip
        monkeypatch.setenv(key, value)  # no_proxy: a proxy set in the environment must not see loopback requests
    yield srv
    srv.close()


def cache_files(tmp_path) -> list[str]:
    folder = tmp_path / "d4rl"
    return sorted(os.listdir(folder)) if folder.exists() else []


def test_the_url_table_names_every_supported_dataset_with_its_cache_file_name():
    assert set(D4RL_URLS) == set(DATASETS)
    for name, spec in DATASETS.items():
        url = d4rl_url(name, D4RL_URL_BASE)
        assert url.startswith("http://rail.eecs.berkeley.edu/datasets/offline_rl/") and url.endswith(
            "/" + spec.d4rl_filename
        )
    assert d4rl_url("door-human-v1", D4RL_URL_BASE).endswith("/hand_dapg_v1/door-human-v1.hdf5")
    assert d4rl_url("hopper-medium-replay-v2", "http://127.0.0.1:9/").endswith(
        "127.0.0.1:9/gym_mujoco_v2/hopper_medium_replay-v2.hdf5"
    )


def test_a_full_download_lands_in_d4rls_cache_with_a_progress_line(server, d4rl_file, tmp_path, capsys):
    path = download_d4rl(NAME)
    assert path == d4rl_cache_path(get_spec(NAME)) == str(tmp_path / "d4rl" / "hopper_medium-v2.hdf5")
    assert open(path, "rb").read() == d4rl_file and cache_files(tmp_path) == ["hopper_medium-v2.hdf5"]
    assert server.requests == [(URL_PATH, None)]
    out = capsys.readouterr().out
    size = f"{len(d4rl_file) / 1e6:.1f}"
    assert re.search(rf"downloading hopper_medium-v2\.hdf5: {size} of {size} MB \(100%\), [\d.]+ MB/s, ETA 0:00:00",
                     out), out  # fmt: skip
    trajectories, source = load_trajectories(NAME)
    assert source == f"d4rl-cache:{path}" and sum(len(t["rewards"]) for t in trajectories) == 1500
    download_d4rl(NAME)  # there already: nothing is asked of the server
    assert len(server.requests) == 1 and "is there already" in capsys.readouterr().out


def test_a_cut_download_resumes_with_a_range_request_from_the_cut(server, d4rl_file, tmp_path):
    server.modes = ["cut"]
    with pytest.raises(DatasetError, match=rf"cut after {CUT:,} of {len(d4rl_file):,} bytes.*run again") as error:
        download_d4rl(NAME)
    assert "\n" not in str(error.value)
    assert cache_files(tmp_path) == ["hopper_medium-v2.hdf5.part"]  # nothing in the final place
    part = tmp_path / "d4rl" / "hopper_medium-v2.hdf5.part"
    assert part.read_bytes() == d4rl_file[:CUT]

    download_d4rl(NAME)
    assert server.requests == [(URL_PATH, None), (URL_PATH, f"bytes={CUT}-")]  # the second asks from the cut on
    assert (tmp_path / "d4rl" / "hopper_medium-v2.hdf5").read_bytes() == d4rl_file
    assert cache_files(tmp_path) == ["hopper_medium-v2.hdf5"]


def test_a_server_that_ignores_range_gets_the_whole_file_again(server, d4rl_file, tmp_path, capsys):
    server.modes = ["cut", "ignore_range"]
    with pytest.raises(DatasetError, match="cut after"):
        download_d4rl(NAME)
    download_d4rl(NAME)
    assert server.requests[1] == (URL_PATH, f"bytes={CUT}-")
    assert (tmp_path / "d4rl" / "hopper_medium-v2.hdf5").read_bytes() == d4rl_file  # not the cut part + a whole copy
    assert (
        "the server does not resume downloads (HTTP 200 to a range request): starting over" in capsys.readouterr().out
    )


def test_a_complete_part_left_before_its_check_is_checked_and_moved_into_place(server, d4rl_file, tmp_path):
    """A process killed after the last byte but before the move leaves a whole part: the server answers the range
    request from its end with 416, and the part is validated and moved without another byte."""
    (tmp_path / "d4rl").mkdir()
    (tmp_path / "d4rl" / "hopper_medium-v2.hdf5.part").write_bytes(d4rl_file)
    download_d4rl(NAME)
    assert server.requests == [(URL_PATH, f"bytes={len(d4rl_file)}-")]
    assert (tmp_path / "d4rl" / "hopper_medium-v2.hdf5").read_bytes() == d4rl_file
    assert cache_files(tmp_path) == ["hopper_medium-v2.hdf5"]


def test_a_404_is_one_line_and_leaves_nothing_in_the_cache(server, tmp_path):
    server.files.clear()
    with pytest.raises(DatasetError) as error:
        download_d4rl(NAME)
    assert str(error.value) == f"download of {server.base}{URL_PATH} failed: HTTP 404 Not Found"
    assert cache_files(tmp_path) == []


def test_a_body_shorter_than_its_content_length_is_an_error_and_not_in_the_final_place(server, d4rl_file, tmp_path):
    server.modes = ["truncated"]
    with pytest.raises(DatasetError, match=rf"cut after {len(d4rl_file):,} of {len(d4rl_file) + 1000:,} bytes"):
        download_d4rl(NAME)
    assert not (tmp_path / "d4rl" / "hopper_medium-v2.hdf5").exists()


@pytest.mark.parametrize(
    "mode, message",
    [("html", "the server sent an HTML page"), ("html_as_data", "is not usable, removed it: .*not a readable HDF5")],
)
def test_an_html_page_is_an_error_and_not_left_in_the_cache(server, tmp_path, mode, message):
    """Labelled as HTML, it is refused before a byte is written; labelled as data, the loader's check rejects it."""
    server.modes = [mode]
    with pytest.raises(DatasetError, match=message) as error:
        download_d4rl(NAME)
    assert "\n" not in str(error.value)
    assert cache_files(tmp_path) == []


def test_a_file_the_loader_rejects_is_removed(server, tmp_path):
    """A complete HDF5 file that is not the dataset (here: hopper's file without actions) is not cached."""
    bad = tmp_path / "bad.hdf5"
    with h5py.File(bad, "w") as f:
        f["observations"] = np.zeros((5, 11), np.float32)
    server.files[URL_PATH] = bad.read_bytes()
    with pytest.raises(DatasetError, match="missing key"):
        download_d4rl(NAME)
    assert cache_files(tmp_path) == []


def test_a_cache_folder_that_cannot_be_written_is_one_line_before_any_request(server, tmp_path, monkeypatch):
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("D4RL_DATASET_DIR", str(tmp_path / "a-file" / "d4rl"))
    with pytest.raises(DatasetError, match=r"^cannot write .*hopper_medium-v2\.hdf5\.part: Not a directory"):
        download_d4rl(NAME)
    assert server.requests == []


def test_grpo_dt_download_fetches_the_data_its_pretraining_reads(server, tmp_path):
    """The user's command, `python grpo_dt.py --env-id hopper-medium-v2 --download`, at tiny settings: the data is
    fetched before the pretraining, which finds it in D4RL's cache."""
    pre = "--hidden-size 16 --n-layer 1 --n-head 1 --batch-size 8 --context 4 --num-updates 4 --eval-episodes 1"
    cmd = [sys.executable, os.path.join(ROOT, "grpo_dt.py"), "--env-id", NAME, "--download", "--no-cuda",
           f"--pretrain-flags={pre} --warmup-steps 2 --no-cuda", "--iterations", "1", "--n-traj-sample", "1",
           "--n-reset-points", "1", "--group-size", "2", "--l-eval", "5", "--n-batch", "2",
           "--eval-episodes", "1"]  # fmt: skip
    out = subprocess.run([*cmd, "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    cached = str(tmp_path / "d4rl" / "hopper_medium-v2.hdf5")
    assert f"downloaded {server.base}{URL_PATH} to {cached}" in out.stdout
    assert f"from d4rl-cache:{cached}" in out.stdout  # the pretraining's data line
    assert server.requests == [(URL_PATH, None)]


def test_a_failed_download_is_one_line_and_a_non_zero_exit(server, tmp_path):
    server.files.clear()
    cmd = [sys.executable, os.path.join(ROOT, "pretrain_dt.py"), "--env-id", NAME, "--download", "--run-dir",
           str(tmp_path / "run"), "--no-cuda"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    assert out.returncode != 0
    assert out.stderr.strip() == f"error: download of {server.base}{URL_PATH} failed: HTTP 404 Not Found"
    assert cache_files(tmp_path) == []
