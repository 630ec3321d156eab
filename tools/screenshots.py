"""Screenshots of a Rerun recording in the real Rerun web viewer, at chosen times on the `sim_time` timeline.

Usage:
    python tools/screenshots.py RUN.rrd --out DIR [--times 0,2.5,20] [--timeout 240]

Writes DIR/sim_time_<t>.png (1600x1000) for each time t in seconds. Without --times it takes t = 0, the closest
approach (the time of the smallest `/clearance/center/obstacle_N` scalar over all obstacles) and the end of the run
(the last time on `sim_time`), both read from the .rrd with `rerun.chunk.RrdReader`.

How: `rerun --serve-web RUN.rrd` (the rerun-sdk's CLI, run with this Python) serves the web viewer over HTTP and the
recording over gRPC on two free loopback ports; headless Chromium (software WebGL2, SwiftShader) opens the viewer,
driven over the DevTools protocol. Neither a blueprint nor a `#when=sim_time@...` URL fragment can place the time
cursor (the viewer follows the streamed data to its end), so the script sends the web viewer's own Viewer Control API
a `SetTimeCursor` request (paused), protobuf-encoded by hand, through `window._handle.viewer_control`. Each screenshot
is taken once two consecutive captures are identical, and the viewer's state is checked to hold the requested time.
The time panel is collapsed to its one-line bar, which still shows the current time, to leave room for the plots.

Needs: rerun-sdk 0.46 (field numbers of its `viewer_control.proto`), `websockets`, and Chromium (`apt-get install
chromium`, or the lighter `chromium-headless-shell`, whose chase view comes out inside the hull; or --chromium
PATH). Software rendering is slow: it takes 20-40 s to load, then 15-60 s per screenshot.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from contextlib import ExitStack
from pathlib import Path
from typing import Any, NoReturn

import websockets

CHROMIUM_FLAGS = [
    "--headless=new",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--window-size=1600,1000",
    "--no-sandbox",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-port=0",
]
WIDTH, HEIGHT = 1600, 1000
PAUSED = 1  # rerun.viewer_control.v1alpha1.PlayState.PLAY_STATE_PAUSED


class Fail(Exception):
    """An error reported as one line on stderr."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        raise SystemExit(f"screenshots.py: error: {message}")


# --- reading the recording ------------------------------------------------------------------------------------------


def key_times(rrd: Path) -> tuple[float | None, float]:
    """(time of closest approach or None, last time) on `sim_time`, in seconds."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    end, best = 0, (float("inf"), 0)
    try:
        for chunk in RrdReader(rrd).stream().filter(has_timeline="sim_time"):
            batch = chunk.to_record_batch()
            t = batch.column("sim_time").cast(pa.int64()).to_numpy()
            end = max(end, int(t.max(initial=0)))
            if chunk.entity_path.startswith("/clearance/center/") and "Scalars:scalars" in batch.schema.names:
                v = batch.column("Scalars:scalars").flatten().to_numpy()
                if len(v) == len(t) and len(v) and v.min() < best[0]:
                    best = (float(v.min()), int(t[v.argmin()]))
    except Exception as e:  # a broken file is reported in one line
        raise Fail(f"cannot read {rrd}: {e}") from e
    if end == 0:
        raise Fail(f"{rrd} has no data on the timeline sim_time")
    return (None if best[0] == float("inf") else best[1] / 1e9), end / 1e9


# --- protobuf, just enough for the Viewer Control API ---------------------------------------------------------------


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while n > 0x7F:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    return bytes([*out, n])


def _msg(num: int, payload: bytes) -> bytes:
    return _varint(num << 3 | 2) + _varint(len(payload)) + payload


def _int(num: int, value: int) -> bytes:
    return _varint(num << 3) + _varint(value)


def set_time_request(ns: int) -> bytes:
    """ViewerControlRequest{set_time_cursor: {timeline: {name: sim_time}, time: {time: ns}, play_state: PAUSED}}."""
    return _msg(6, _msg(2, _msg(1, b"sim_time")) + _msg(3, _int(1, ns)) + _int(5, PAUSED))


def fields(buf: bytes) -> dict[int, list[Any]]:
    """Decode one protobuf message into {field number: [values]} (varints as int, the rest as bytes)."""
    out: dict[int, list[Any]] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        n = shift = 0
        while True:
            b = buf[i]
            i += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if b < 0x80:
                return n

    while i < len(buf):
        key = varint()
        wire = key & 7
        if wire == 0:
            value: Any = varint()
        elif wire == 2:
            n = varint()
            value, i = buf[i : i + n], i + n
        else:
            n = 8 if wire == 1 else 4
            value, i = buf[i : i + n], i + n
        out.setdefault(key >> 3, []).append(value)
    return out


def sim_time_state(state: bytes) -> tuple[int | None, int | None, int | None]:
    """(end of sim_time, cursor time, play state) of the first recording that has sim_time, from GetStateResponse."""
    for rec in map(fields, fields(state).get(3, [])):  # ViewerRecording
        for tl in map(fields, rec.get(2, [])):  # ViewerTimeline{timeline, time_type, time_range}
            if fields(tl.get(1, [b""])[0]).get(1) == [b"sim_time"]:
                end = fields(tl.get(3, [b""])[0]).get(2, [0])[0]
                cursor = fields(rec.get(3, [b""])[0])  # TimeCursor{timeline, time_type, time}
                now = fields(cursor.get(3, [b""])[0]).get(1, [0])[0] if 3 in cursor else None
                return end, now, rec.get(5, [None])[0]
    return None, None, None


# --- processes ------------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(stack: ExitStack, cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    """Start cmd in its own process group, which is ended (with all its children) when the stack closes."""
    with log.open("wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)

    def stop() -> None:  # SIGTERM to the group, then SIGKILL to whatever is left of it after 5 s
        for sig in (signal.SIGTERM, signal.SIGKILL):
            deadline = time.monotonic() + 5
            try:
                os.killpg(proc.pid, sig)
                while time.monotonic() < deadline:
                    proc.poll()  # reaps the group leader
                    os.killpg(proc.pid, 0)
                    time.sleep(0.1)
            except ProcessLookupError:
                return

    stack.callback(stop)
    return proc


def wait_for(what: str, check: Any, proc: subprocess.Popen[bytes], log: Path, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            last = (log.read_text(errors="replace").strip().splitlines() or ["no output"])[-1]
            raise Fail(f"{what}: process exited ({last})")
        try:
            if result := check():
                return result
        except (OSError, IndexError):  # not up yet, or its port file half written
            pass
        time.sleep(0.2)
    raise Fail(f"{what}: nothing after {timeout:.0f} s")


# --- the browser ----------------------------------------------------------------------------------------------------


class Page:
    """A minimal DevTools protocol client for one page."""

    def __init__(self, ws: Any) -> None:
        self.ws, self.n = ws, 0

    async def call(self, method: str, **params: Any) -> dict[str, Any]:
        self.n += 1
        await self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(await self.ws.recv())
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise Fail(f"DevTools {method}: {msg['error'].get('message')}")
                return dict(msg["result"])

    async def js(self, expression: str) -> Any:
        r = await self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        if "exceptionDetails" in r:
            raise Fail(f"in the viewer: {r['exceptionDetails'].get('exception', {}).get('description', r)}")
        return r["result"].get("value")

    async def png(self) -> bytes:
        return base64.b64decode((await self.call("Page.captureScreenshot", format="png"))["data"])


async def shoot(ws_url: str, url: str, times: list[float], end: float, out: Path, timeout: float) -> None:
    async with websockets.connect(ws_url, max_size=1 << 28, ping_interval=None) as ws:
        page = Page(ws)
        await page.call(
            "Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT, deviceScaleFactor=1, mobile=False
        )
        t0 = time.monotonic()
        await page.call("Page.navigate", url=url)
        while True:  # loaded: the viewer runs and holds sim_time up to the recording's end
            if await page.js("!!window._handle && window._handle.has_panicked()"):
                raise Fail(f"the viewer crashed: {await page.js('window._handle.panic_message()')}")
            state = await page.js("window._handle ? Array.from(window._handle.viewer_state()) : null")
            if (
                state is not None
                and (sim_end := sim_time_state(bytes(state))[0]) is not None
                and sim_end >= round(end * 1e9)
            ):
                break
            if time.monotonic() - t0 > timeout:
                raise Fail(f"the viewer did not load the recording within {timeout:.0f} s (see --timeout)")
            await asyncio.sleep(1)
        print(f"viewer loaded in {time.monotonic() - t0:.0f} s", file=sys.stderr)
        await page.js("window._handle.override_panel_state('time', 'collapsed')")
        for t in times:
            t1, ns = time.monotonic(), round(t * 1e9)
            await page.js(f"window._handle.viewer_control(new Uint8Array({list(set_time_request(ns))})).then(() => 1)")
            last = b""
            while (png := await page.png()) != last and time.monotonic() - t1 < timeout:  # until the frame is settled
                last = png
                await asyncio.sleep(1)
            _, now, play = sim_time_state(bytes(await page.js("Array.from(window._handle.viewer_state())")))
            if png != last or now != ns or play != PAUSED:
                print(
                    f"warning: t={t:g} s: frame settled={png == last}, cursor={now} ns, play state={play}",
                    file=sys.stderr,
                )
            path = out / f"sim_time_{t:07.3f}.png"
            path.write_bytes(png)
            print(f"{path}  (t = {t:.3f} s, {time.monotonic() - t1:.0f} s)")


def main() -> None:
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path, help="the Rerun recording (.rrd)")
    parser.add_argument("--out", type=Path, required=True, help="folder for the PNG files")
    parser.add_argument("--times", help="comma-separated sim_time values in seconds (default: 0, closest, end)")
    parser.add_argument("--timeout", type=float, default=240, help="seconds to wait for the viewer, and per shot")
    parser.add_argument("--chromium", help="Chromium executable (default: chromium on PATH)")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # so that the cleanup below runs
    try:
        if not args.rrd.is_file():
            raise Fail(f"no such .rrd file: {args.rrd}")
        names = [args.chromium] if args.chromium else ["chromium", "chromium-browser", "google-chrome",
                                                        "chromium-headless-shell"]  # fmt: skip
        chromium = next((p for p in map(shutil.which, names) if p), None)
        if chromium is None:
            raise Fail(f"no Chromium found ({', '.join(names)}); install Debian's chromium or pass --chromium")
        try:
            times = [float(x) for x in args.times.split(",")] if args.times else []
        except ValueError:
            raise Fail(f"--times must be comma-separated seconds, got {args.times!r}") from None
        closest, end = key_times(args.rrd)
        if not times and closest is None:
            raise Fail(f"{args.rrd} has no /clearance/center/obstacle_N scalars on sim_time; pass --times")
        times = times or [0.0, closest or 0.0, end]
        args.out.mkdir(parents=True, exist_ok=True)
        with ExitStack() as stack:
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="rrshots-")))
            web, grpc = free_port(), free_port()
            rerun_cmd = [
                sys.executable,
                "-m",
                "rerun_cli",
                "--serve-web",
                str(args.rrd.resolve()),
                "--bind",
                "127.0.0.1",
            ]
            rerun = start(stack, [*rerun_cmd, "--port", str(grpc), "--web-viewer-port", str(web)], tmp / "rerun.log")
            wait_for(
                "rerun server",
                lambda: urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2).status == 200,
                rerun,
                tmp / "rerun.log",
                60,
            )
            profile = tmp / "profile"
            browser = start(
                stack, [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "about:blank"], tmp / "chromium.log"
            )
            port = wait_for(
                "chromium",
                lambda: (profile / "DevToolsActivePort").read_text().split()[0],
                browser,
                tmp / "chromium.log",
                60,
            )
            targets = wait_for(
                "chromium page",
                lambda: json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2)),
                browser,
                tmp / "chromium.log",
                30,
            )
            ws_url = next(t["webSocketDebuggerUrl"] for t in targets if t["type"] == "page")
            url = (
                f"http://127.0.0.1:{web}/?renderer=webgl&persist=0&url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
            )
            asyncio.run(shoot(ws_url, url, times, end, args.out, args.timeout))
    except Fail as e:
        sys.exit(f"screenshots.py: error: {e}")
    except (OSError, websockets.WebSocketException) as e:
        sys.exit(f"screenshots.py: error: {type(e).__name__}: {e}")
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
