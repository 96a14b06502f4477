#!/usr/bin/env python3
"""Open a Rerun recording in the Rerun web viewer in headless Chromium, measure how long it takes
to load, and save a screenshot of its default layout.

    python3 viz/screenshot.py RUN.rrd OUT.png [--width 1600] [--height 1000] [--timeout 900]

Prints one JSON object: the file size, "download_s" (until the browser has received the whole
file), "settled_s" (until the screen first looked as it does at the end: the recording decoded
and drawn, the viewer idle; sampled every --interval seconds, so this is an upper bound with
that resolution) and the screenshot path.

How: the .rrd is served over HTTP (with CORS) from a local port, the web viewer by
`python3 -m rerun --serve-web` (the viewer of the installed `rerun-sdk`, which must be the
crate's version: pip install "rerun-sdk==0.36.3"), and Debian's `chromium` runs headless with
SwiftShader WebGL, driven over the DevTools protocol (pip install websocket-client). Every
process is started in its own process group and stopped with it. Not part of the test suite:
loading the demo takes minutes on two cores.
"""

import argparse
import functools
import http.server
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request

import websocket  # websocket-client
from PIL import Image, ImageChops, ImageStat


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CorsHandler(http.server.SimpleHTTPRequestHandler):
    def end_headers(self):
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args):
        pass


def serve_dir(directory, port):
    handler = functools.partial(CorsHandler, directory=directory)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


def wait_listening(port, timeout=60):
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"nothing listens on port {port} after {timeout} s")


def start(cmd, log):
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


def stop(proc):
    """TERM the process group, KILL what is left after 10 s."""
    if proc is None or proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


class Cdp:
    """A minimal DevTools-protocol client for one page."""

    def __init__(self, ws_url):
        self.ws = websocket.create_connection(ws_url, timeout=120, suppress_origin=True)
        self.next_id = 0
        self.events = []

    def call(self, method, **params):
        self.next_id += 1
        my_id = self.next_id
        self.ws.send(json.dumps({"id": my_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my_id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append((time.time(), msg))

    def screenshot(self):
        import base64

        data = self.call("Page.captureScreenshot", format="png")["data"]
        return Image.open(io.BytesIO(base64.b64decode(data))).convert("RGB")


def difference(a, b):
    """Mean absolute difference of two screenshots (gray, 200 x 125), 0-255."""
    small = (200, 125)
    d = ImageChops.difference(a.convert("L").resize(small), b.convert("L").resize(small))
    return ImageStat.Stat(d).mean[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("rrd")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--timeout", type=float, default=900, help="give up after this many s")
    ap.add_argument("--interval", type=float, default=5, help="seconds between samples")
    ap.add_argument("--stable", type=int, default=4, help="unchanged samples that end the wait")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "chromium")
    ap.add_argument("--samples", help="also save every sampled screenshot in this folder")
    args = ap.parse_args()

    rrd = os.path.abspath(args.rrd)
    if not os.path.isfile(rrd):
        sys.exit(f"no such recording: {rrd}")
    tmp = tempfile.mkdtemp(prefix="flowloop-shot-")
    procs = []
    http_server = None
    try:
        http_port, web_port, grpc_port, cdp_port = (free_port() for _ in range(4))
        http_server = serve_dir(os.path.dirname(rrd), http_port)
        log = open(os.path.join(tmp, "rerun.log"), "w")
        procs.append(
            start(
                [sys.executable, "-m", "rerun", "--serve-web", "--web-viewer-port",
                 str(web_port), "--port", str(grpc_port), "--hide-welcome-screen"],
                log,
            )
        )
        wait_listening(web_port)
        chrome_log = open(os.path.join(tmp, "chromium.log"), "w")
        procs.append(
            start(
                [args.chromium, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--ignore-gpu-blocklist", "--hide-scrollbars",
                 f"--window-size={args.width},{args.height}",
                 f"--remote-debugging-port={cdp_port}",
                 f"--user-data-dir={os.path.join(tmp, 'profile')}", "about:blank"],
                chrome_log,
            )
        )
        wait_listening(cdp_port)
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{cdp_port}/json/list"))
        page = next(t for t in targets if t.get("type") == "page")
        cdp = Cdp(page["webSocketDebuggerUrl"])
        cdp.call("Page.enable")
        cdp.call("Network.enable")
        cdp.call(
            "Emulation.setDeviceMetricsOverride",
            width=args.width, height=args.height, deviceScaleFactor=1, mobile=False,
        )
        rrd_url = f"http://127.0.0.1:{http_port}/{urllib.parse.quote(os.path.basename(rrd))}"
        url = (
            f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(rrd_url, safe='')}"
            "&renderer=webgl"
        )
        t0 = time.time()
        cdp.call("Page.navigate", url=url)

        samples = []  # (seconds, screenshot)
        unchanged = 0
        while time.time() - t0 < args.timeout:
            time.sleep(args.interval)
            shot = cdp.screenshot()
            t = time.time() - t0
            if samples and difference(samples[-1][1], shot) < 0.5:
                unchanged += 1
            else:
                unchanged = 0
            samples.append((t, shot))
            if args.samples:
                os.makedirs(args.samples, exist_ok=True)
                shot.save(os.path.join(args.samples, f"{len(samples):03d}-{t:06.1f}s.png"))
            print(f"{t:7.1f} s: {'unchanged' if unchanged else 'changing'}", file=sys.stderr)
            if unchanged >= args.stable:
                break
        final_t, final = samples[-1]
        settled = next(t for t, s in samples if difference(s, final) < 0.5)
        # The download: the rrd request's loadingFinished event.
        request_ids = {
            m["params"]["requestId"]
            for _, m in cdp.events
            if m["method"] == "Network.requestWillBeSent"
            and m["params"]["request"]["url"] == rrd_url
        }
        finished = [
            ts for ts, m in cdp.events
            if m["method"] == "Network.loadingFinished" and m["params"]["requestId"] in request_ids
        ]
        final.save(args.out, optimize=True)
        print(
            json.dumps(
                {
                    "rrd": rrd,
                    "bytes": os.path.getsize(rrd),
                    "download_s": round(finished[0] - t0, 1) if finished else None,
                    "settled_s": round(settled, 1),
                    "stable": unchanged >= args.stable,
                    "sampled_until_s": round(final_t, 1),
                    "interval_s": args.interval,
                    "screenshot": os.path.abspath(args.out),
                    "size": [args.width, args.height],
                }
            )
        )
    finally:
        for p in reversed(procs):
            stop(p)
        if http_server is not None:
            http_server.shutdown()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
