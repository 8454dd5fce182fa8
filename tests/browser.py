"""Open an HTML page in headless Chromium and list what a reader would find broken.

Used by the report's browser test and by any other page the pipeline writes
(``study.html``): ``check_page(path)`` returns the problems found, an empty
list for a page that works.

Chromium is driven over the DevTools protocol through a pipe
(``--remote-debugging-pipe``: JSON messages separated by NUL bytes on file
descriptors 3 and 4, the transport Playwright itself uses). That needs no
Python package, no TCP port (tests running side by side cannot collide) and
no browser download: only Debian's ``chromium``.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import select
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CHROMIUM_NAMES = ("chromium", "chromium-browser")
# As this machine's notes say Chromium runs headless here: no sandbox as root, no GPU, and no background
# networking (its connections would be refused by the closed network, many at a time).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-extensions",
    "--hide-scrollbars",
    "--remote-debugging-pipe",
)
TIMEOUT_S = 60.0
SUBPIXEL_PX = 1.0  # layout widths are fractional: overflow by less than a pixel is rounding

# Evaluated in the page once it has loaded: every image decoded, what overflows the page, numbers that wrap.
_PAGE_CHECKS = """
(async () => {
  const images = [...document.images];
  await Promise.all(images.map(image => image.decode().catch(() => null)));
  const width = document.documentElement.clientWidth;
  const lines = element => {
    const range = document.createRange();
    range.selectNodeContents(element);
    return new Set([...range.getClientRects()].map(rect => Math.round(rect.top))).size;
  };
  const name = element => element.id ? `#${element.id}` : element.tagName.toLowerCase();
  return {
    width: width,
    scrollWidth: document.documentElement.scrollWidth,
    images: images.map(image => ({
      alt: image.alt, complete: image.complete, naturalWidth: image.naturalWidth,
      right: image.getBoundingClientRect().right})),
    tables: [...document.querySelectorAll("table")].map((table, index) => ({
      name: table.id ? `#${table.id}` : `table ${index + 1}`,
      right: table.getBoundingClientRect().right,
      scrollWidth: table.scrollWidth,
      parentWidth: table.parentElement.clientWidth})),
    wrapped: [...document.querySelectorAll("td.num")]
      .filter(cell => cell.textContent.trim() && lines(cell) > 1)
      .map(cell => `${name(cell.closest("table"))}: "${cell.textContent.trim()}"`),
    firstScreen: FIRST_SCREEN.map(selector => {
      const element = document.querySelector(selector);
      return {selector: selector, found: element !== null,
              bottom: element ? element.getBoundingClientRect().bottom + window.scrollY : null};
    }),
    height: window.innerHeight,
  };
})()
"""


def chromium() -> str | None:
    """The Chromium executable, or None when it is not installed."""
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class _Pipe:
    """The DevTools protocol over Chromium's pipe: requests with ids, events kept as they arrive."""

    process: subprocess.Popen
    write_fd: int
    read_fd: int
    events: list[dict[str, Any]] = field(default_factory=list)
    buffer: bytes = b""
    next_id: int = 0

    def call(self, method: str, params: dict | None = None, *, session: str | None = None) -> dict:
        self.next_id += 1
        message: dict[str, Any] = {"id": self.next_id, "method": method, "params": params or {}}
        if session is not None:
            message["sessionId"] = session
        os.write(self.write_fd, json.dumps(message).encode() + b"\0")
        while True:
            reply = self._receive()
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_for(self, method: str, *, session: str) -> dict:
        while True:
            for index, event in enumerate(self.events):
                if event.get("method") == method and event.get("sessionId") == session:
                    return self.events.pop(index)
            self.events.append(self._receive())

    def _receive(self) -> dict:
        deadline = time.monotonic() + TIMEOUT_S
        while b"\0" not in self.buffer:
            left = deadline - time.monotonic()
            ready, _, _ = select.select([self.read_fd], [], [], max(left, 0.0))
            if not ready:
                raise TimeoutError(f"Chromium sent nothing for {TIMEOUT_S:g} s")
            chunk = os.read(self.read_fd, 1 << 20)
            if not chunk:
                raise RuntimeError(f"Chromium closed the DevTools pipe (exit code {self.process.poll()})")
            self.buffer += chunk
        message, self.buffer = self.buffer.split(b"\0", 1)
        return json.loads(message)


# Run in a fresh Python just before Chromium: put the two pipe ends on fds 3 and 4, then become Chromium.
_TRAMPOLINE = (
    "import os, sys; os.dup2(int(sys.argv[1]), 3); os.dup2(int(sys.argv[2]), 4); "
    "os.execv(sys.argv[3], sys.argv[3:])"
)


def _above_the_standard_fds(fd: int) -> int:
    """``fd`` moved to 10 or above, so that putting one pipe end on fd 3 or 4 cannot overwrite the other."""
    moved = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return moved


def _launch(executable: str, profile: Path) -> _Pipe:
    to_chromium_read, to_chromium_write = os.pipe()
    from_chromium_read, from_chromium_write = os.pipe()
    to_chromium_read = _above_the_standard_fds(to_chromium_read)
    from_chromium_write = _above_the_standard_fds(from_chromium_write)
    # Chromium reads commands on fd 3 and writes replies on fd 4.
    command = [
        sys.executable,
        "-c",
        _TRAMPOLINE,
        str(to_chromium_read),
        str(from_chromium_write),
        executable,
        *CHROMIUM_FLAGS,
        f"--user-data-dir={profile}",
        "about:blank",
    ]
    process = subprocess.Popen(
        command,
        pass_fds=(to_chromium_read, from_chromium_write),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(to_chromium_read)
    os.close(from_chromium_write)
    return _Pipe(process, to_chromium_write, from_chromium_read)


def _console_problems(events: list[dict[str, Any]]) -> list[str]:
    problems = []
    for event in events:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            text = " ".join(
                str(arg.get("value", arg.get("description", ""))) for arg in params.get("args", [])
            )
            problems.append(f"console {params.get('type')}: {text}")
        elif method == "Runtime.exceptionThrown":
            details = params.get("exceptionDetails", {})
            problems.append(f"uncaught exception: {details.get('exception', {}).get('description', details)}")
        elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
            entry = params["entry"]
            problems.append(
                f"console error ({entry.get('source')}): {entry.get('text')} {entry.get('url', '')}"
            )
    return problems


def _layout_problems(found: dict[str, Any]) -> list[str]:
    problems = []
    for element in found["firstScreen"]:
        if not element["found"]:
            problems.append(f"nothing matches {element['selector']!r} (expected in the first screen)")
        elif element["bottom"] > found["height"] + SUBPIXEL_PX:
            problems.append(
                f"{element['selector']!r} ends at {element['bottom']:.0f} px, below the first screen "
                f"({found['height']} px)"
            )
    width = found["width"]
    if found["scrollWidth"] > width + SUBPIXEL_PX:
        problems.append(
            f"the page is {found['scrollWidth']} px wide in a {width} px window (scrolls sideways)"
        )
    for image in found["images"]:
        if not image["complete"] or image["naturalWidth"] <= 0:
            problems.append(f"image not loaded: {image['alt'] or '(no alt text)'}")
        elif image["right"] > width + SUBPIXEL_PX:
            problems.append(f"image wider than the page: {image['alt']}")
    for table in found["tables"]:
        if table["right"] > width + SUBPIXEL_PX or table["scrollWidth"] > table["parentWidth"] + SUBPIXEL_PX:
            size = f"{table['scrollWidth']} px in {table['parentWidth']} px"
            problems.append(f"table {table['name']} overflows the page ({size})")
    problems += [f"a number wraps onto two lines in {cell}" for cell in found["wrapped"]]
    return problems


def check_page(
    path: Path,
    *,
    width_px: int = 1280,
    height_px: int = 800,
    screenshot: Path | None = None,
    full_page: Path | None = None,
    first_screen: Sequence[str] = (),
) -> list[str]:
    """Open ``path`` in headless Chromium and return what is broken (an empty list: nothing).

    Checks that every image loaded (``naturalWidth`` > 0) and fits the page,
    that no table is wider than the page or its container, that no number in a
    ``td.num`` cell wraps onto a second line, that the page does not scroll
    sideways, and that nothing was written to the console as an error (uncaught
    exceptions, failed loads, ``console.error``).

    Parameters
    ----------
    path : Path
        The HTML file.
    width_px, height_px : int
        The window, CSS pixels (the default is a laptop's screen).
    screenshot : Path, optional
        Where to save a PNG of the first screen (what a reader sees on opening it).
    full_page : Path, optional
        Where to save a PNG of the whole page.
    first_screen : sequence of str
        CSS selectors of elements that must be wholly in the first screen (visible without scrolling).

    Raises
    ------
    FileNotFoundError
        When Chromium is not installed (see :func:`chromium`) or ``path`` does not exist.
    """
    executable = chromium()
    if executable is None:
        raise FileNotFoundError("chromium is not installed (Debian: apt-get install chromium)")
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such page")
    with tempfile.TemporaryDirectory(prefix="whip-chromium-") as profile:
        pipe = _launch(executable, Path(profile))
        try:
            return _inspect(pipe, path, width_px, height_px, screenshot, full_page, first_screen)
        finally:
            _close(pipe)


def _inspect(
    pipe: _Pipe,
    path: Path,
    width_px: int,
    height_px: int,
    screenshot: Path | None,
    full_page: Path | None,
    first_screen: Sequence[str],
) -> list[str]:
    target = pipe.call("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = pipe.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
    for domain in ("Runtime.enable", "Log.enable", "Page.enable"):
        pipe.call(domain, session=session)
    pipe.call(
        "Emulation.setDeviceMetricsOverride",
        {"width": width_px, "height": height_px, "deviceScaleFactor": 1, "mobile": False},
        session=session,
    )
    pipe.call("Page.navigate", {"url": path.as_uri()}, session=session)
    pipe.wait_for("Page.loadEventFired", session=session)
    found = pipe.call(
        "Runtime.evaluate",
        {
            "expression": f"const FIRST_SCREEN = {json.dumps(list(first_screen))};\n{_PAGE_CHECKS}",
            "awaitPromise": True,
            "returnByValue": True,
        },
        session=session,
    )
    if "exceptionDetails" in found:
        raise RuntimeError(f"the page checks failed to run: {found['exceptionDetails']}")
    problems = _layout_problems(found["result"]["value"])
    if screenshot is not None:
        _save(pipe.call("Page.captureScreenshot", {"format": "png"}, session=session), screenshot)
    if full_page is not None:
        shot = pipe.call(
            "Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True}, session=session
        )
        _save(shot, full_page)
    return problems + _console_problems(pipe.events)


def _save(shot: dict, path: Path) -> None:
    Path(path).write_bytes(base64.b64decode(shot["data"]))


def _close(pipe: _Pipe) -> None:
    with contextlib.suppress(RuntimeError, TimeoutError, OSError):  # already gone
        pipe.call("Browser.close")
    try:
        pipe.process.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pipe.process.kill()
        pipe.process.wait()
    os.close(pipe.write_fd)
    os.close(pipe.read_fd)
