"""Fetch a file over HTTP into a cache: resumable, moved into place only when complete and valid, with progress.

``download_file(url, path, validate)`` streams ``url`` into ``<path>.part`` and moves it to ``path`` only once the
body is complete and ``validate(part)`` accepts it, so ``path`` never holds a partial file. An interrupted download
(a cut connection, Ctrl-C, a killed process) keeps its ``.part``; the next call asks for the rest with an HTTP
Range request and appends it. A server that ignores Range answers 200 with the whole file, and the part starts
over. A body shorter than its Content-Length is an error that keeps the part (to be resumed); an HTML page or a
file that ``validate`` rejects is an error that deletes the part, so neither is left in the cache.

HTTP client: the standard library's urllib. A download needs one GET with a Range header, the status, three headers
and a streamed body; urllib does all of that (redirects and the ``*_proxy`` variables included) and adds no package
to pin. requests (here only as a dependency of wandb) and httpx (not in requirements.txt) would add a dependency for
nothing this file uses.

D4RL's addresses: ``D4RL_URLS``, transcribed from D4RL's ``d4rl/infos.py`` (``DATASET_URLS``: its loops over the
Gym-MuJoCo v2 and Adroit v1 names, and the ``antmaze-*-v2`` entries; github.com/Farama-Foundation/D4RL). The
environment variable ``PUREDT_D4RL_URL_BASE`` replaces their common prefix ``D4RL_URL_BASE`` (a mirror, or the
tests' server on the loopback address).
"""

from __future__ import annotations

import fcntl
import http.client
import os
import re
import sys
import time
import urllib.error
import urllib.request
from typing import Callable, Optional

from common.envs import DatasetError

D4RL_URL_BASE = "http://rail.eecs.berkeley.edu/datasets/offline_rl"
# Dataset name -> address under D4RL_URL_BASE (d4rl/infos.py's DATASET_URLS, for the names PureDT supports).
D4RL_URLS = {
    "hopper-random-v2": "gym_mujoco_v2/hopper_random-v2.hdf5",
    "hopper-medium-v2": "gym_mujoco_v2/hopper_medium-v2.hdf5",
    "hopper-medium-replay-v2": "gym_mujoco_v2/hopper_medium_replay-v2.hdf5",
    "walker2d-random-v2": "gym_mujoco_v2/walker2d_random-v2.hdf5",
    "walker2d-medium-v2": "gym_mujoco_v2/walker2d_medium-v2.hdf5",
    "walker2d-medium-replay-v2": "gym_mujoco_v2/walker2d_medium_replay-v2.hdf5",
    "ant-random-v2": "gym_mujoco_v2/ant_random-v2.hdf5",
    "ant-medium-v2": "gym_mujoco_v2/ant_medium-v2.hdf5",
    "ant-medium-replay-v2": "gym_mujoco_v2/ant_medium_replay-v2.hdf5",
    "door-human-v1": "hand_dapg_v1/door-human-v1.hdf5",
    "door-cloned-v1": "hand_dapg_v1/door-cloned-v1.hdf5",
    "hammer-human-v1": "hand_dapg_v1/hammer-human-v1.hdf5",
    "hammer-cloned-v1": "hand_dapg_v1/hammer-cloned-v1.hdf5",
    "pen-human-v1": "hand_dapg_v1/pen-human-v1.hdf5",
    "pen-cloned-v1": "hand_dapg_v1/pen-cloned-v1.hdf5",
    "antmaze-umaze-v2": "ant_maze_v2/Ant_maze_u-maze_noisy_multistart_False_multigoal_False_sparse_fixed.hdf5",
    "antmaze-umaze-diverse-v2": "ant_maze_v2/Ant_maze_u-maze_noisy_multistart_True_multigoal_True_sparse_fixed.hdf5",
}
CHUNK_BYTES = 1 << 20  # read and write 1 MiB at a time
TIMEOUT_S = 60.0  # seconds without a byte before the connection counts as lost (it can be resumed)
PROGRESS_TTY_S = 0.5  # a terminal's progress line is redrawn this often
PROGRESS_LOG_S = 10.0  # output that is not a terminal (a log file) gets a line this often
MB = 1e6


def d4rl_url(name: str, base: Optional[str] = None) -> str:
    """D4RL's address of dataset ``name``, under ``base`` (default ``$PUREDT_D4RL_URL_BASE`` or D4RL's host)."""
    if name not in D4RL_URLS:
        raise DatasetError(f"no D4RL download address for '{name}'; known: {', '.join(D4RL_URLS)}")
    base = base or os.environ.get("PUREDT_D4RL_URL_BASE") or D4RL_URL_BASE
    return f"{base.rstrip('/')}/{D4RL_URLS[name]}"


def _clock(seconds: float) -> str:
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


class Progress:
    """One line of progress: done and total size, the rate of this session's bytes, the time left at that rate.
    Redrawn in place on a terminal; on other output (a log file), a line every PROGRESS_LOG_S seconds."""

    def __init__(self, label: str, total: Optional[int], start: int, stream=None):
        self.label, self.total, self.start = label, total, start
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self.t0 = self.last = time.monotonic()

    def line(self, done: int) -> str:
        elapsed = max(time.monotonic() - self.t0, 1e-9)
        rate = (done - self.start) / elapsed  # bytes/s of this session (a resumed part's bytes are not counted)
        size = f"{done / MB:.1f} of {self.total / MB:.1f} MB ({100 * done / max(self.total, 1):.0f}%)" if self.total \
            else f"{done / MB:.1f} MB"  # fmt: skip
        eta = f", ETA {_clock((self.total - done) / rate)}" if self.total and rate > 0 else ""
        return f"downloading {self.label}: {size}, {rate / MB:.2f} MB/s{eta}"

    def update(self, done: int, last: bool = False) -> None:
        now = time.monotonic()
        if not last and now - self.last < (PROGRESS_TTY_S if self.tty else PROGRESS_LOG_S):
            return
        self.last = now
        if self.tty:
            self.stream.write("\r" + self.line(done) + ("\n" if last else ""))
        else:
            self.stream.write(self.line(done) + "\n")
        self.stream.flush()


def _open(url: str, have: int) -> http.client.HTTPResponse:
    """The server's response to a GET of ``url`` from byte ``have`` on (a Range request when ``have`` > 0)."""
    headers = {"Range": f"bytes={have}-"} if have else {}
    try:
        return urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=TIMEOUT_S)
    except urllib.error.HTTPError as error:
        if error.code == 416:  # nothing from byte `have` on: the part already holds the whole file, or more
            return error  # an HTTPError is also a response; the caller reads its Content-Range
        raise DatasetError(f"download of {url} failed: HTTP {error.code} {error.reason}") from None
    except (urllib.error.URLError, OSError, http.client.HTTPException) as error:
        reason = getattr(error, "reason", error)
        raise DatasetError(f"download of {url} failed: {reason} (no network, or the server is down?)") from None


def _range_start_and_total(response) -> tuple[int, Optional[int]]:
    """(first byte of the body, size of the whole file or None) from the status and the headers."""
    content_range = response.headers.get("Content-Range", "")
    if response.status == 206:
        match = re.fullmatch(r"bytes (\d+)-\d+/(\d+|\*)", content_range.strip())
        if match is None:
            raise DatasetError(f"unreadable Content-Range {content_range!r} in a partial response")
        return int(match[1]), None if match[2] == "*" else int(match[2])
    length = response.headers.get("Content-Length")
    return 0, int(length) if length is not None and length.isdigit() else None


def download_file(url: str, path: str, validate: Callable[[str], object], label: Optional[str] = None) -> str:
    """Download ``url`` to ``path`` (module docstring): resumes ``<path>.part``, checks the size, runs
    ``validate(part)`` (which raises a DatasetError for a bad file), then moves the part into place. Returns ``path``.
    Every failure is a one-line DatasetError; ``path`` is only ever absent or complete and valid."""
    label = label or os.path.basename(path)
    part = path + ".part"
    try:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        out = open(part, "ab")  # creates the part, or keeps what an earlier attempt wrote
    except OSError as error:  # a cache folder under a file, or one this user cannot write
        raise DatasetError(f"cannot write {part}: {error.strerror} (D4RL_DATASET_DIR moves D4RL's cache)") from None
    with out:
        # Two processes appending to one part would corrupt it. A POSIX record lock (lockf), not flock: HDF5 takes
        # a flock of its own when validate opens the part, and the two kinds do not conflict. The lock ends with the
        # process (kill -9 included), or when validate's reader closes the file, just before the move into place.
        try:
            fcntl.lockf(out, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise DatasetError(f"{part}: another process is downloading it; let it finish") from None
        have = out.seek(0, os.SEEK_END)
        try:
            response = _open(url, have)
        except DatasetError:
            if have == 0:
                os.remove(part)  # nothing fetched: leave nothing behind
            raise
        with response:
            if response.status == 416:
                match = re.fullmatch(r"bytes \*/(\d+)", response.headers.get("Content-Range", "").strip())
                if match is None or int(match[1]) != have:  # not this file's size: start over next time
                    os.remove(part)
                    raise DatasetError(f"download of {url}: the server refused to resume {part}; removed it, run "
                                       "again to start over")  # fmt: skip
                done, total = have, have  # the part was complete (an earlier attempt stopped before validating)
            else:
                done, total = _receive(response, out, url, part, have, label)
        if total is not None and done < total:
            raise DatasetError(f"download of {url} cut after {done:,} of {total:,} bytes; {part} keeps them: run "
                               "again with --download to fetch the rest")  # fmt: skip
        try:
            validate(part)
        except DatasetError as error:
            os.remove(part)
            raise DatasetError(f"the file downloaded from {url} is not usable, removed it: {error}") from None
        os.replace(part, path)  # atomic on one file system
    print(f"downloaded {url} to {path} ({done / MB:.1f} MB)")
    return path


def _receive(response, out, url: str, part: str, have: int, label: str) -> tuple[int, Optional[int]]:
    """Append the response's body to ``out`` (an open part that holds ``have`` bytes): (bytes in the part now,
    the whole file's size or None)."""
    if response.headers.get("Content-Type", "").split(";")[0].strip().lower() == "text/html":
        if have == 0:
            os.remove(part)
        raise DatasetError(f"download of {url}: the server sent an HTML page, not the data file (an error or login "
                           "page; is the address right?)")  # fmt: skip
    start, total = _range_start_and_total(response)
    if response.status == 206 and start != have:
        os.remove(part)
        raise DatasetError(f"download of {url}: asked for bytes from {have:,}, the server sent them from {start:,}; "
                           f"removed {part}, run again to start over")  # fmt: skip
    if response.status != 206:
        if have:
            print(f"the server does not resume downloads (HTTP {response.status} to a range request): starting over")
        out.seek(0)
        out.truncate()  # a 200's body is the whole file, and its Content-Length the whole size
    elif total is None:
        length = response.headers.get("Content-Length")
        total = have + int(length) if length is not None and length.isdigit() else None
    done = start
    progress = Progress(label, total, start)
    try:
        while True:
            chunk = response.read(CHUNK_BYTES)
            if not chunk:  # the end of the body, or a connection closed early (http.client returns b"" for both)
                break
            out.write(chunk)
            done += len(chunk)
            progress.update(done)
    except (OSError, http.client.HTTPException) as error:  # reset, timeout: what was written stays in the part
        progress.update(done, last=True)  # ends a terminal's line before the error's
        raise DatasetError(
            f"download of {url} interrupted after {done:,} bytes ({error}); {part} keeps them: run "
            "again with --download to fetch the rest"
        ) from None
    finally:
        out.flush()
        os.fsync(out.fileno())
    progress.update(done, last=True)
    return done, total
