"""``multiflex view`` in a real browser: headless Chromium loads the page while a recorded
deburr_2 run is replayed over Zenoh; two screenshots must show both robots (pixels of
their colours) and show them moving.

Chromium is driven through the DevTools protocol on a pipe (``--remote-debugging-pipe``:
NUL-separated JSON on fds 3/4), so nothing but the Debian ``chromium`` package is needed.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.common import bridge as br

REPO = Path(__file__).resolve().parents[2]
CELL = REPO / "deploy" / "cells" / "deburr.toml"
JOB = REPO / "deploy" / "jobs" / "deburr_2.toml"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ROBOT_RGB = {
    "r1": (0xE6, 0x55, 0x0D),
    "r2": (0x31, 0x82, 0xBD),
}  # services.report.plots.ROBOT_COLOURS

pytestmark = pytest.mark.integration




@pytest.fixture(scope="module")
def run(deburr2_run: dict[str, Path]) -> dict[str, Path]:
    return deburr2_run


def _spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    with log.open("wb") as fh:
        return subprocess.Popen(
            [sys.executable, *args],
            cwd=REPO,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )


def _stop(p: subprocess.Popen[Any], timeout_s: float = 10.0) -> None:
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5.0)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass


def _wait_url(log: Path, p: subprocess.Popen[bytes], timeout_s: float = 60.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert p.poll() is None, log.read_text()
        for line in log.read_text().splitlines():
            if line.startswith("view: http://127.0.0.1:"):
                return line.split(" ", 1)[1].strip()
        time.sleep(0.1)
    raise AssertionError(f"view did not start: {log.read_text()}")


def _get_json(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.loads(r.read())


def _wait_frames(url: str, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    frame: dict[str, Any] = {}
    while time.monotonic() < deadline:
        frame = _get_json(url + "frame.json")
        robots = frame.get("robots", {})
        if robots and all(r.get("have_state") and r.get("task") for r in robots.values()):
            return frame
        time.sleep(0.2)
    raise AssertionError(f"no robot states reached the view: {frame}")


class Chromium:
    """Headless Chromium driven over ``--remote-debugging-pipe``."""

    def __init__(self, profile: Path, width: int = 1000, height: int = 700) -> None:
        assert CHROMIUM is not None
        cmd_r, cmd_w = os.pipe()  # we write commands -> chromium reads fd 3
        ev_r, ev_w = os.pipe()  # chromium writes fd 4 -> we read
        flags = [
            "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--no-first-run", "--no-default-browser-check", "--disable-extensions", "--mute-audio",
            "--hide-scrollbars", "--remote-debugging-pipe", f"--user-data-dir={profile}",
            f"--window-size={width},{height}", "about:blank",
        ]  # fmt: skip
        shell = f'exec 3<&{cmd_r} 4>&{ev_w} {cmd_r}<&- {ev_w}>&-; exec "$0" "$@"'
        self.proc = subprocess.Popen(
            ["bash", "-c", shell, CHROMIUM, *flags],
            pass_fds=(cmd_r, ev_w), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )  # fmt: skip
        os.close(cmd_r)
        os.close(ev_w)
        self._w = os.fdopen(cmd_w, "wb", buffering=0)
        self._r = os.fdopen(ev_r, "rb", buffering=0)
        self._id = 0
        self._replies: dict[int, dict[str, Any]] = {}
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.session = ""

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = self._r.read(65536)
            except (OSError, ValueError):
                chunk = b""
            if not chunk:
                with self._cv:
                    self._cv.notify_all()
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg:
                    with self._cv:
                        self._replies[msg["id"]] = msg
                        self._cv.notify_all()

    def call(
        self,
        method: str,
        params: dict[str, Any] | None = None,
        *,
        session: bool = True,
        timeout_s: float = 30.0,
    ) -> dict[str, Any]:
        self._id += 1
        cid = self._id
        msg: dict[str, Any] = {"id": cid, "method": method, "params": params or {}}
        if session and self.session:
            msg["sessionId"] = self.session
        self._w.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while cid not in self._replies:
                left = deadline - time.monotonic()
                assert left > 0 and self.proc.poll() is None, f"chromium: no reply to {method}"
                self._cv.wait(min(left, 0.5))
            reply = self._replies.pop(cid)
        assert "error" not in reply, reply
        return reply.get("result", {})

    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", {"url": url}, session=False)["targetId"]
        self.session = self.call(
            "Target.attachToTarget", {"targetId": target, "flatten": True}, session=False
        )["sessionId"]

    def screenshot(self) -> np.ndarray:
        from PIL import Image

        reply: dict[str, Any] = {}
        for _ in range(50):  # until the page is committed and attached
            try:
                reply = self.call("Page.captureScreenshot", {"format": "png"})
                break
            except AssertionError as exc:
                if "Not attached" not in str(exc):
                    raise
                time.sleep(0.2)
        data = base64.b64decode(reply["data"])
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"), dtype=np.int16)

    def close(self) -> None:
        try:
            self.call("Browser.close", session=False, timeout_s=5.0)
        except AssertionError:
            pass
        for f in (self._w, self._r):
            try:
                f.close()
            except OSError:
                pass
        _stop(self.proc, 5.0)


def _mask(px: np.ndarray, rgb: tuple[int, int, int], tol: int = 10) -> np.ndarray:
    return np.abs(px - np.array(rgb)).max(axis=2) <= tol


@pytest.mark.skipif(
    CHROMIUM is None, reason="needs Debian's chromium package (.ci/run installs it)"
)
def test_browser_shows_the_robots_moving_during_a_replay(
    run: dict[str, Path], tmp_path: Path
) -> None:
    session, port = br.open_hub()
    cfg = br.write_config(br.load_config(None, br.peer_overrides(port)), tmp_path / "peer.json5")
    view = _spawn(
        [
            "-m",
            "services.cli",
            "view",
            "--cell",
            str(CELL),
            "--zenoh-config",
            str(cfg),
            "--http-port",
            "0",
        ],
        tmp_path / "view.log",
    )
    replay = None
    browser = None
    try:
        url = _wait_url(tmp_path / "view.log", view)
        scene = _get_json(url + "scene.json")
        assert [r["colour"] for r in scene["robots"]] == ["#e6550d", "#3182bd"]
        # both robots move between 8 s and 16 s of the recording
        replay = _spawn(
            [
                "-m",
                "services.cli",
                "replay",
                str(run["recording"]),
                "--zenoh-config",
                str(cfg),
                "--loop",
                "--start",
                "8",
                "--end",
                "16",
            ],
            tmp_path / "replay.log",
        )
        frame = _wait_frames(url)
        assert {r["subtask"] for r in frame["robots"].values()} <= {"Idle", "RM", "NRM", "NMA"}
        assert all(r["label"].startswith(f"{n}: ") for n, r in frame["robots"].items())
        browser = Chromium(tmp_path / "chrome")
        browser.open(url)
        shots = []
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:  # wait until the page has drawn both robots
            px = browser.screenshot()
            if all(_mask(px, rgb).sum() > 300 for rgb in ROBOT_RGB.values()):
                shots.append(px)
                break
            time.sleep(0.3)
        assert shots, "robots never appeared in the page"
        moved = 0
        for _ in range(8):  # a later screenshot must differ where the robots are
            time.sleep(0.7)
            px = browser.screenshot()
            for rgb in ROBOT_RGB.values():
                assert _mask(px, rgb).sum() > 300
            moved = int(
                sum((_mask(px, rgb) ^ _mask(shots[0], rgb)).sum() for rgb in ROBOT_RGB.values())
            )
            if moved > 200:
                shots.append(px)
                break
        assert moved > 200, f"robots did not move between screenshots ({moved} pixels changed)"
        from PIL import Image

        for k, px in enumerate(shots):
            Image.fromarray(px.astype(np.uint8)).save(tmp_path / f"view_{k}.png")
        frame = _get_json(url + "frame.json")
        assert frame["received"] > 50
        vox = _get_json(url + "voxels.json")
        assert any(len(v) > 0 for v in vox.values()), "no reserved voxels shown"
    finally:
        if browser is not None:
            browser.close()
        if replay is not None:
            _stop(replay)
        _stop(view)
        session.close()


def test_view_replays_a_recording_in_process(run: dict[str, Path], tmp_path: Path) -> None:
    view = _spawn(
        [
            "-m",
            "services.cli",
            "view",
            "--replay",
            str(run["recording"]),
            "--http-port",
            "0",
            "--speed",
            "4",
            "--no-loop",
            "--duration",
            "60",
        ],
        tmp_path / "view.log",
    )
    try:
        url = _wait_url(tmp_path / "view.log", view)
        assert "replay of run.mcap" in _get_json(url + "scene.json")["source"]
        first = _wait_frames(url)
        time.sleep(1.0)
        later = _get_json(url + "frame.json")
        assert later["t"] > first["t"]
        caps0 = first["robots"]["r1"]["caps"]
        assert len(caps0) >= 8 and all(len(c) == 7 for c in caps0)
        with urllib.request.urlopen(url, timeout=5) as r:
            page = r.read().decode()
        assert (
            "<canvas" in page
            and "EventSource" in page
            and "http" not in page.split("<script>", 1)[1]
        )
    finally:
        _stop(view)
