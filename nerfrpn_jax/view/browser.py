"""A web page in headless Chromium, driven over the DevTools protocol: screenshot and console.

`capture(url)` starts the browser (`find_browser`: ``$NERFRPN_BROWSER``, else ``chromium``,
``chromium-browser``, ``google-chrome`` on the PATH) with a new empty profile and no
network services of its own (`CHROMIUM_FLAGS`), WebGL through SwiftShader, opens ``url`` in a
viewport of ``width`` x ``height`` CSS pixels (device pixel ratio 1), waits until a
non-empty ``<canvas>`` exists and the page text contains ``wait_text``, lets ``settle_frames``
animation frames pass and the picture stop changing, then returns a `Capture`: the PNG,
the pixels, the canvas rectangle, where the canvas is not covered, and every console message,
exception and log entry of the page. The DevTools client is the `websockets` package (a dependency of viser).
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np

BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--mute-audio", "--hide-scrollbars",
)

# The page's largest non-empty <canvas> (the 3D view), or null.
LARGEST_CANVAS = ("[...document.querySelectorAll('canvas')].filter(c => c.width * c.height > 0)"
                  ".sort((a, b) => b.width * b.height - a.width * a.height)[0] || null")


class BrowserError(RuntimeError):
    """The browser is missing, did not start, or the page did not become ready in time."""


@dataclasses.dataclass
class ConsoleMessage:
    """One message of the page: ``level`` is "error", "warning", "info", "log", "debug" or
    "verbose"; ``kind`` says where it came from ("console", "exception" or "log")."""

    level: str
    text: str
    kind: str


@dataclasses.dataclass
class Capture:
    """A screenshot of a page and what its console said.

    Attributes:
      png: the screenshot as PNG bytes.
      image: (H, W, 3) uint8 pixels of the viewport.
      canvas_rect: (x, y, width, height) of the largest canvas, CSS pixels (= image pixels).
      canvas_visible: (H, W) bool, True where that canvas is the topmost element (not under
        a panel, a label or a notification), sampled every ``mask_stride`` pixels.
      console: every message, in order.
    """

    png: bytes
    image: np.ndarray
    canvas_rect: tuple[float, float, float, float]
    canvas_visible: np.ndarray
    console: list[ConsoleMessage]

    def errors(self) -> list[ConsoleMessage]:
        return [m for m in self.console if m.level == "error"]


def find_browser() -> str | None:
    """The Chromium executable: ``$NERFRPN_BROWSER`` or the first of `BROWSER_NAMES` on the PATH."""
    override = os.environ.get("NERFRPN_BROWSER")
    if override:
        return shutil.which(override) or (override if os.path.isfile(override) else None)
    for name in BROWSER_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


class _DevTools:
    """A minimal DevTools protocol client of one page target."""

    def __init__(self, ws_url: str):
        from websockets.sync.client import connect

        self.ws = connect(ws_url, max_size=None, open_timeout=30)
        self.next_id = 0
        self.console: list[ConsoleMessage] = []

    def _record(self, message: dict) -> None:
        method, params = message.get("method"), message.get("params", {})
        if method == "Runtime.consoleAPICalled":
            level = {"warning": "warning", "error": "error", "assert": "error", "debug": "debug"}.get(
                params.get("type"), "log")
            text = " ".join(str(a.get("value", a.get("description", a.get("type", ""))))
                            for a in params.get("args", []))
            self.console.append(ConsoleMessage(level, text, "console"))
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            text = details.get("exception", {}).get("description") or details.get("text", "")
            self.console.append(ConsoleMessage("error", text, "exception"))
        elif method == "Log.entryAdded":
            entry = params.get("entry", {})
            self.console.append(ConsoleMessage(entry.get("level", "info"), entry.get("text", ""), "log"))

    def call(self, method: str, timeout: float = 60.0, **params):
        self.next_id += 1
        mid = self.next_id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                raise BrowserError(f"DevTools {method}: no answer in {timeout:.0f} s")
            message = json.loads(self.ws.recv(timeout=left))
            if message.get("id") == mid:
                if "error" in message:
                    raise BrowserError(f"DevTools {method}: {message['error']}")
                return message.get("result", {})
            self._record(message)

    def evaluate(self, expression: str, await_promise: bool = False):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True,
                           awaitPromise=await_promise)
        if "exceptionDetails" in result:
            raise BrowserError(f"evaluating {expression[:60]!r}: {result['exceptionDetails'].get('text')}")
        return result.get("result", {}).get("value")

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])

    def close(self) -> None:
        self.ws.close()


def _devtools_port(profile: str, process: subprocess.Popen, timeout: float) -> int:
    marker = os.path.join(profile, "DevToolsActivePort")
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if process.poll() is not None:
            raise BrowserError(f"the browser exited at start (status {process.returncode})")
        try:
            with open(marker) as f:
                first = f.readline().strip()
            if first:
                return int(first)
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise BrowserError(f"the browser wrote no DevTools port in {timeout:.0f} s")


def _page_target(port: int, timeout: float) -> str:
    end = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=5) as r:
                targets = json.load(r)
            pages = [t for t in targets if t.get("type") == "page"]
            if pages:
                return pages[0]["webSocketDebuggerUrl"]
        except OSError:
            pass
        if time.monotonic() > end:
            raise BrowserError("the browser has no page target")
        time.sleep(0.1)


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"), np.uint8)


def _visible_mask(tools: _DevTools, width: int, height: int, stride: int) -> np.ndarray:
    js = (f"(() => {{ const c = {LARGEST_CANVAS}; const out = []; "
          f"for (let y = 0; y < {height}; y += {stride}) {{ let row = ''; "
          f"for (let x = 0; x < {width}; x += {stride}) "
          "row += document.elementFromPoint(x + 0.5, y + 0.5) === c ? '1' : '0'; out.push(row); } "
          "return out; })()")
    rows = tools.evaluate(js)
    coarse = np.array([[ch == "1" for ch in row] for row in rows], bool)
    full = np.repeat(np.repeat(coarse, stride, axis=0), stride, axis=1)
    return full[:height, :width]


def capture(url: str, *, width: int = 960, height: int = 640, wait_text: str | None = None,
            timeout_s: float = 180.0, settle_frames: int = 3, close_notifications: bool = True,
            mask_stride: int = 8, browser: str | None = None) -> Capture:
    """Loads ``url`` headless and returns its `Capture` (module doc).

    ``close_notifications`` clicks the close buttons of the page's notifications (viser warns
    that WebGL runs in software, which it does here) before the screenshot.

    Raises:
      BrowserError: no browser, it did not start, or the page was not ready within ``timeout_s``
        (the message has the console's last lines).
    """
    exe = browser or find_browser()
    if exe is None:
        raise BrowserError(f"no Chromium found (tried $NERFRPN_BROWSER, {', '.join(BROWSER_NAMES)}); "
                           "install one, e.g. `apt-get install chromium`")
    profile = tempfile.mkdtemp(prefix="nerfrpn-browser-")
    args = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-port=0",
            f"--window-size={width},{height}", "about:blank"]
    process = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)
    tools = None
    try:
        port = _devtools_port(profile, process, 30.0)
        tools = _DevTools(_page_target(port, 30.0))
        for domain in ("Runtime", "Log", "Page"):
            tools.call(f"{domain}.enable")
        tools.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                   mobile=False)
        tools.call("Page.navigate", url=url)
        ready = f"!!({LARGEST_CANVAS})" + (
            f" && document.body.innerText.includes({json.dumps(wait_text)})" if wait_text else "")
        end = time.monotonic() + timeout_s
        while not tools.evaluate(ready):
            if time.monotonic() > end:
                tail = "; ".join(f"{m.level}: {m.text[:200]}" for m in tools.console[-5:])
                raise BrowserError(f"{url}: no canvas{' with ' + repr(wait_text) if wait_text else ''} after "
                                   f"{timeout_s:.0f} s (console: {tail or 'empty'})")
            time.sleep(0.25)
        frames = (f"new Promise(r => {{ let n = {settle_frames}; "
                  "const f = () => (--n > 0 ? requestAnimationFrame(f) : r(true)); "
                  "requestAnimationFrame(f); })")
        if close_notifications:
            tools.evaluate("document.querySelectorAll('.mantine-Notification-closeButton')"
                           ".forEach(b => b.click())")
        tools.evaluate(frames, await_promise=True)
        png = tools.screenshot()
        while time.monotonic() < end:  # until two screenshots in a row agree
            time.sleep(0.5)
            again = tools.screenshot()
            if again == png:
                break
            png = again
        rect = tools.evaluate(f"(() => {{ const r = ({LARGEST_CANVAS}).getBoundingClientRect(); "
                              "return [r.x, r.y, r.width, r.height]; })()")
        visible = _visible_mask(tools, width, height, mask_stride)
        return Capture(png, _pixels(png), tuple(float(v) for v in rect), visible, list(tools.console))
    finally:
        if tools is not None:
            tools.close()
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        shutil.rmtree(profile, ignore_errors=True)
