"""A screenshot of a web page in headless Chromium, taken after the page has had time to
run (through the DevTools protocol: ``--screenshot`` fires at the load event, before a
WebAssembly viewer such as Rerun's has drawn anything)."""

from __future__ import annotations

import base64
import json
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def screenshot(
    url: str, out: Path, *, wait_s: float = 25.0, size: tuple[int, int] = (1280, 800)
) -> None:
    """Opens ``url`` in headless Chromium (software WebGL/WebGPU), waits ``wait_s``
    seconds and writes the page as PNG to ``out``."""
    import websocket  # websocket-client: the DevTools protocol's transport

    if CHROMIUM is None:
        raise RuntimeError("no chromium on PATH")
    port = free_port()
    browser = subprocess.Popen(
        [CHROMIUM, "--headless=new", "--no-sandbox", f"--window-size={size[0]},{size[1]}",
         f"--remote-debugging-port={port}", "--remote-allow-origins=*",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        tabs: list[dict[str, str]] = []
        for _ in range(150):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json"))
                break
            except OSError:
                time.sleep(0.2)
        page = next(t for t in tabs if t.get("type") == "page")
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=120)
        calls = 0

        def call(method: str, **params: object) -> dict[str, object]:
            nonlocal calls
            calls += 1
            ws.send(json.dumps({"id": calls, "method": method, "params": params}))
            while True:
                message = json.loads(ws.recv())
                if message.get("id") == calls:
                    return dict(message.get("result", {}))

        call("Page.navigate", url=url)
        time.sleep(wait_s)
        data = call("Page.captureScreenshot", format="png")["data"]
        out.write_bytes(base64.b64decode(str(data)))
        ws.close()
    finally:
        browser.kill()
        browser.wait()
