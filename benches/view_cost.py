#!/usr/bin/env python3
"""The viewer's cost to the loop: tick lateness p99 of `manikin serve` (timer clock, 1 kHz, with
`device-sim`) without a viewer, with `manikin view` alone, and with `manikin view` plus a headless
chromium page streaming from it (the browser on the same machine), in alternating runs of one
sitting. Prints one line per run and the medians with their ratio to the run without a viewer.

    cargo build && python3 benches/view_cost.py [--bin target/debug/manikin] [--duration 20] [--rounds 3]

Needs chromium and chromedriver (apt-get install chromium chromium-driver). Not a test: a
benchmark (figures go in docs/guide/view.md, never in an assertion).
"""

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import tempfile
import time
import urllib.request


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port, timeout=30):
    end = time.time() + timeout
    while time.time() < end:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            time.sleep(0.05)
    raise RuntimeError(f"nothing listens on port {port}")


class WebDriver:
    def __init__(self, profile):
        self.port = free_port()
        self.proc = subprocess.Popen(["chromedriver", f"--port={self.port}"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wait_port(self.port)
        args = ["--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                "--enable-unsafe-swiftshader", "--window-size=1024,768",
                f"--user-data-dir={profile}"]
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": shutil.which("chromium"), "args": args}}}}
        self.sid = self.req("POST", "/session", caps)["value"]["sessionId"]

    def req(self, method, path, body=None):
        data = None if body is None else json.dumps(body).encode()
        r = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", data=data, method=method,
                                   headers={"Content-Type": "application/json"})
        return json.loads(urllib.request.urlopen(r, timeout=60).read())

    def goto(self, url):
        self.req("POST", f"/session/{self.sid}/url", {"url": url})

    def js(self, expr):
        return self.req("POST", f"/session/{self.sid}/execute/sync",
                        {"script": f"return {expr};", "args": []})["value"]

    def close(self):
        try:
            self.req("DELETE", f"/session/{self.sid}")
        finally:
            self.proc.kill()
            self.proc.wait()


def run(binary, duration, mode, tmp, n):
    with_view = mode != "none"
    prefix = f"viewcost{os.getpid()}_{n}"
    summary = os.path.join(tmp, f"serve{n}.json")
    quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    serve = subprocess.Popen([binary, "serve", "--prefix", prefix, "--contacts", "--quiet",
                              "--duration", str(duration), "--summary", summary], **quiet)
    procs = []
    driver = None
    frames = None
    try:
        time.sleep(1.0)
        procs.append(subprocess.Popen([binary, "device-sim", "--prefix", prefix, "--quiet"], **quiet))
        if with_view:
            port = free_port()
            procs.append(subprocess.Popen([binary, "view", "--prefix", prefix, "--contacts",
                                           "--bind", f"127.0.0.1:{port}", "--quiet"], **quiet))
            wait_port(port)
        if mode == "page":
            driver = WebDriver(os.path.join(tmp, f"profile{n}"))
            driver.goto(f"http://127.0.0.1:{port}/")
        serve.wait(timeout=duration + 60)
        if driver:
            frames = driver.js("[manikinView.frames, performance.now()]")
    finally:
        if driver:
            driver.close()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    # Every process of the instance has ended: remove what iceoryx2 keeps of its domain.
    for d in ("/dev/shm", "/tmp/iceoryx2"):
        for root, dirs, files in os.walk(d, topdown=False):
            for f in files + dirs:
                if f.startswith(prefix + "_"):
                    path = os.path.join(root, f)
                    shutil.rmtree(path, ignore_errors=True) if os.path.isdir(path) else os.remove(path)
    s = json.load(open(summary))
    return s["lateness_us"]["p99"], s["ticks"], s["overruns"], frames


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--bin", default="target/debug/manikin")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rounds", type=int, default=3)
    a = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="view_cost_")
    modes = {"none": "no viewer", "view": "view, no page", "page": "view + page"}
    p99 = {m: [] for m in modes}
    n = 0
    for r in range(a.rounds):
        for m in modes:
            late, ticks, overruns, frames = run(a.bin, a.duration, m, tmp, n)
            n += 1
            p99[m].append(late)
            drawn = f", page drew {frames[0]} frames" if frames else ""
            print(f"round {r} {modes[m]:>14}: lateness p99 {late:.1f} us, {ticks} ticks, "
                  f"{overruns} overruns{drawn}", flush=True)
    base = statistics.median(p99["none"])
    print("median lateness p99: " + ", ".join(
        f"{modes[m]} {statistics.median(p99[m]):.1f} us (x{statistics.median(p99[m]) / base:.2f})"
        for m in modes))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
