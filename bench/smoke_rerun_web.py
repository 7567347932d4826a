"""Smoke check of `geohat-data view STORE --rerun --web`: serve the web viewer on localhost, open
it in headless Chromium with software WebGL (SwiftShader), and save a screenshot.

    python bench/smoke_rerun_web.py /tmp/rendered/pick.zarr --episodes 0 -o docs/images/view_rerun.png

Chromium is driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`: JSON
messages ending in NUL on fds 3 and 4), so nothing beyond Chromium itself is needed. The viewer
is a WebAssembly app that loads and streams after the page's load event, so the screenshot is
taken once consecutive captures stop changing (or at --wait-s). Not part of CI.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--use-gl=angle",
    "--use-angle=swiftshader",  # software WebGL: no GPU on these machines
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--hide-scrollbars",
    "--no-first-run",
    "--remote-debugging-pipe",
)


class DevTools:
    """The DevTools protocol over Chromium's pipe: requests written to its fd 3, replies and
    events read from its fd 4."""

    def __init__(self, chromium: str, width: int, height: int) -> None:
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def wire_fds() -> None:  # the child sees them as fds 3 and 4 (dup2: inheritable)
            os.dup2(to_child_r, 3)
            os.dup2(from_child_w, 4)

        self.proc = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, f"--window-size={width},{height}", "about:blank"],
            preexec_fn=wire_fds,
            close_fds=False,  # closing would also close fds 3 and 4; our pipes are non-inheritable
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._buf = b""
        self._next_id = 0

    def call(self, method: str, session: str | None = None, **params: object) -> dict:
        self._next_id += 1
        msg: dict = {"id": self._next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        while True:
            reply = self._read()
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def _read(self) -> dict:
        while b"\0" not in self._buf:
            chunk = os.read(self._from_child, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def screenshot(url: str, out: Path, width: int, height: int, wait_s: float) -> float:
    """Load `url`, capture PNGs every 2 s until two in a row are equal (after 8 s at least) or
    `wait_s` passes; writes the last one to `out`, returns the seconds waited."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        sys.exit("chromium is not installed (Debian: apt-get install -y chromium)")
    dt = DevTools(chromium, width, height)
    try:
        target = dt.call("Target.createTarget", url="about:blank")["targetId"]
        session = dt.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
        dt.call(
            "Emulation.setDeviceMetricsOverride",
            session,
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )
        dt.call("Page.enable", session)
        dt.call("Page.navigate", session, url=url)
        start = time.monotonic()
        last = b""
        while True:
            time.sleep(2.0)
            png = base64.b64decode(dt.call("Page.captureScreenshot", session, format="png")["data"])
            waited = time.monotonic() - start
            if (png == last and waited >= 8.0) or waited >= wait_s:
                break
            last = png
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        return waited
    finally:
        dt.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("store", type=Path)
    ap.add_argument("--episodes", default="0")
    ap.add_argument("--point-stride", type=int, default=1)
    ap.add_argument("-o", "--out", type=Path, default=Path("rerun_web.png"))
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=900)
    ap.add_argument("--wait-s", type=float, default=60.0)
    args = ap.parse_args()

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{repo}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    cmd = [
        sys.executable, "-m", "geohat_data.cli", "view", str(args.store), "--rerun", "--web",
        "--episodes", args.episodes, "--point-stride", str(args.point_stride),
    ]  # fmt: skip
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    try:
        url = None
        t0 = time.monotonic()
        for line in server.stdout:  # type: ignore[union-attr]
            print(line, end="")
            if m := re.search(r"web viewer: (\S+)", line):
                url = m.group(1)
                break
        if url is None:
            sys.exit(f"view --rerun --web exited with {server.wait()} before serving")
        print(f"served in {time.monotonic() - t0:.1f} s; opening {url}")
        waited = screenshot(url, args.out, args.width, args.height, args.wait_s)
        print(f"screenshot {args.out} ({args.out.stat().st_size} bytes) after {waited:.0f} s")
    finally:
        server.terminate()
        server.wait(timeout=30)


if __name__ == "__main__":
    main()
