"""Headless Chromium, driven over the Chrome DevTools Protocol (CDP), for the viewer's and the
dashboard's tests and `kiln bench viewer`.

`Chromium()` starts the browser with its own throw-away profile and a DevTools port it picks
itself (read back from the profile's `DevToolsActivePort`); `browser.open(url)` loads a page in
its tab and returns a `Page`, one CDP websocket session: `evaluate` runs a JavaScript expression
and returns its JSON value (awaiting a promise), `wait_for` polls an expression until it is
truthy, `screenshot` returns (and optionally writes) a PNG. Console messages and uncaught
exceptions are kept in `page.console`, and quoted in every error, so a failing page says why.

Without a GPU, WebGL2 runs on SwiftShader (`--enable-unsafe-swiftshader`); note that
`--use-gl=swiftshader` would switch WebGL off. Everything talks to 127.0.0.1 only.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect

FLAGS = (
    "--headless",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-extensions",
    "--mute-audio",
    "--hide-scrollbars",
    # Keeps requestAnimationFrame and timers running at full rate in a page nobody looks at.
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-backgrounding-occluded-windows",
)
EXECUTABLES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class BrowserError(RuntimeError):
    """The browser could not start, a page failed to load, or a script threw."""


def find_chromium() -> str | None:
    """The Chromium executable: `KILN_CHROMIUM` if set, else the first of `EXECUTABLES` on PATH."""
    named = os.environ.get("KILN_CHROMIUM")
    if named:
        return named if shutil.which(named) else None
    return next((path for name in EXECUTABLES if (path := shutil.which(name))), None)


class Chromium:
    """One headless browser process (a context manager); see the module docstring."""

    def __init__(
        self,
        width: int = 1280,
        height: int = 720,
        executable: str | None = None,
        extra_flags: tuple[str, ...] = (),
        timeout: float = 60.0,
    ) -> None:
        self.width, self.height, self.timeout = width, height, timeout
        self.executable = executable or find_chromium()
        if self.executable is None:
            raise BrowserError(
                "no Chromium found: install Debian's `chromium` (make install does) "
                "or point KILN_CHROMIUM at one"
            )
        self.extra_flags = tuple(extra_flags)
        self._process: subprocess.Popen | None = None
        self._profile: str | None = None
        self._port: int | None = None
        self._pages: list[Page] = []

    def __enter__(self) -> Chromium:
        self._profile = tempfile.mkdtemp(prefix="kiln-chromium-")
        log = open(Path(self._profile) / "chromium.log", "wb")  # noqa: SIM115 (closed with it)
        command = [
            self.executable,
            *FLAGS,
            *self.extra_flags,
            f"--user-data-dir={self._profile}",
            "--remote-debugging-address=127.0.0.1",
            "--remote-debugging-port=0",
            f"--window-size={self.width},{self.height}",
            "about:blank",
        ]
        self._process = subprocess.Popen(command, stdout=log, stderr=log, stdin=subprocess.DEVNULL)
        log.close()
        try:
            self._port = self._wait_for_port()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        for page in self._pages:
            page.close()
        self._pages.clear()
        if self._process is not None:
            self._process.terminate()
            try:
                self._process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
            self._process = None
        if self._profile is not None:
            shutil.rmtree(self._profile, ignore_errors=True)
            self._profile = None

    def open(self, url: str, timeout: float | None = None) -> Page:
        """A new tab showing `url`, loaded (its `load` event fired)."""
        target = self._http("PUT", "/json/new?about:blank")
        page = Page(target["webSocketDebuggerUrl"], self.timeout)
        self._pages.append(page)
        page.set_viewport(self.width, self.height)
        page.navigate(url, timeout or self.timeout)
        return page

    def _wait_for_port(self) -> int:
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self._process.poll() is not None:
                raise BrowserError(
                    f"Chromium exited with {self._process.returncode}: {self._log()}"
                )
            if marker.exists():
                lines = marker.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)
        raise BrowserError(f"Chromium did not open its DevTools port in {self.timeout:.0f} s")

    def _http(self, method: str, path: str) -> dict:
        request = urllib.request.Request(f"http://127.0.0.1:{self._port}{path}", method=method)
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        with opener.open(request, timeout=self.timeout) as response:
            return json.loads(response.read())

    def _log(self) -> str:
        path = Path(self._profile or "") / "chromium.log"
        return path.read_text(errors="replace")[-2000:] if path.exists() else ""


class Page:
    """One tab's CDP session."""

    def __init__(self, websocket_url: str, timeout: float) -> None:
        self.timeout = timeout
        self.console: list[str] = []
        self._ids = itertools.count(1)
        self._events: list[dict] = []
        self._stack = contextlib.ExitStack()
        self._socket = self._stack.enter_context(
            connect(
                websocket_url, max_size=None, open_timeout=timeout, proxy=None, compression=None
            )
        )
        self.send("Page.enable")
        self.send("Runtime.enable")

    def close(self) -> None:
        self._stack.close()

    def send(self, method: str, timeout: float | None = None, **params) -> dict:
        """Sends one CDP command and returns its result; events that arrive meanwhile are kept."""
        message_id = next(self._ids)
        self._socket.send(json.dumps({"id": message_id, "method": method, "params": params}))
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            message = self._receive(deadline, method)
            if message.get("id") == message_id:
                if "error" in message:
                    raise BrowserError(f"{method}: {message['error'].get('message')}")
                return message.get("result", {})

    def navigate(self, url: str, timeout: float | None = None) -> None:
        self._events.clear()
        result = self.send("Page.navigate", url=url)
        if result.get("errorText"):
            raise BrowserError(f"could not load {url}: {result['errorText']}")
        self._wait_event("Page.loadEventFired", timeout or self.timeout)

    def evaluate(self, expression: str, timeout: float | None = None):
        """The JSON value of a JavaScript expression (a promise is awaited)."""
        result = self.send(
            "Runtime.evaluate",
            timeout=timeout,
            expression=expression,
            awaitPromise=True,
            returnByValue=True,
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"script failed: {text}\n{self._console_tail()}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float | None = None, interval: float = 0.1):
        """Polls `expression` until its value is truthy; returns that value."""
        deadline = time.monotonic() + (timeout or self.timeout)
        while True:
            value = self.evaluate(expression)
            if value:
                return value
            if time.monotonic() > deadline:
                raise BrowserError(f"timed out waiting for {expression!r}\n{self._console_tail()}")
            time.sleep(interval)

    def screenshot(self, path: str | Path | None = None) -> bytes:
        """A PNG of the viewport; written to `path` when given."""
        png = base64.b64decode(self.send("Page.captureScreenshot", format="png")["data"])
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_bytes(png)
        return png

    def drag(
        self,
        start: tuple[float, float],
        end: tuple[float, float],
        steps: int = 8,
        button: str = "left",
    ) -> None:
        """A mouse drag from `start` to `end` (CSS pixels) in `steps` moves, as a user does."""
        buttons = {"left": 1, "right": 2, "middle": 4}[button]
        self.send("Input.dispatchMouseEvent", type="mouseMoved", x=start[0], y=start[1])
        self.send(
            "Input.dispatchMouseEvent",
            type="mousePressed",
            x=start[0],
            y=start[1],
            button=button,
            buttons=buttons,
            clickCount=1,
        )
        for k in range(1, steps + 1):
            x = start[0] + (end[0] - start[0]) * k / steps
            y = start[1] + (end[1] - start[1]) * k / steps
            self.send(
                "Input.dispatchMouseEvent",
                type="mouseMoved",
                x=x,
                y=y,
                button=button,
                buttons=buttons,
            )
        self.send(
            "Input.dispatchMouseEvent",
            type="mouseReleased",
            x=end[0],
            y=end[1],
            button=button,
            buttons=0,
            clickCount=1,
        )

    def pinch(
        self, centre: tuple[float, float], start_gap: float, end_gap: float, steps: int = 8
    ) -> None:
        """Two fingers on a touch screen moving apart (or together) about `centre`."""
        self.send("Emulation.setTouchEmulationEnabled", enabled=True, maxTouchPoints=2)

        def points(gap: float) -> list[dict]:
            return [
                {"x": centre[0] - gap / 2, "y": centre[1], "id": 0},
                {"x": centre[0] + gap / 2, "y": centre[1], "id": 1},
            ]

        self.send("Input.dispatchTouchEvent", type="touchStart", touchPoints=points(start_gap))
        for k in range(1, steps + 1):
            gap = start_gap + (end_gap - start_gap) * k / steps
            self.send("Input.dispatchTouchEvent", type="touchMove", touchPoints=points(gap))
        self.send("Input.dispatchTouchEvent", type="touchEnd", touchPoints=[])

    def press(self, key: str) -> None:
        """One key typed (a printable character such as "]" or "3")."""
        self.send("Input.dispatchKeyEvent", type="keyDown", key=key, text=key)
        self.send("Input.dispatchKeyEvent", type="keyUp", key=key)

    def set_viewport(self, width: int, height: int) -> None:
        self.send(
            "Emulation.setDeviceMetricsOverride",
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def _receive(self, deadline: float, waiting_for: str) -> dict:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise BrowserError(f"timed out waiting for {waiting_for}\n{self._console_tail()}")
        try:
            message = json.loads(self._socket.recv(timeout=remaining))
        except TimeoutError:
            raise BrowserError(
                f"timed out waiting for {waiting_for}\n{self._console_tail()}"
            ) from None
        if "method" in message:
            self._note(message)
        return message

    def _note(self, event: dict) -> None:
        self._events.append(event)
        params = event.get("params", {})
        if event["method"] == "Runtime.consoleAPICalled":
            text = " ".join(str(arg.get("value", arg.get("description"))) for arg in params["args"])
            self.console.append(f"console.{params['type']}: {text}")
        elif event["method"] == "Runtime.exceptionThrown":
            details = params["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            self.console.append(f"uncaught: {text}")

    def _wait_event(self, method: str, timeout: float) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            for event in self._events:
                if event["method"] == method:
                    return event
            self._receive(deadline, method)

    def _console_tail(self) -> str:
        return "page console:\n" + "\n".join(self.console[-20:]) if self.console else ""
