"""Open a local HTML page in headless Chromium (Debian's `chromium`) as a user would, and report what
loaded: every image's natural size and every console error, exception and failed request.

Chromium is driven through the DevTools protocol over `--remote-debugging-pipe` (NUL-terminated JSON on
file descriptors 3 and 4): no port, no extra Python package. Every wait has a deadline, and the browser's
process group is killed in a `finally`, so a hung browser cannot hang the test suite.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# flags of a headless browser on a closed network (background networking / sync / updates would
# each try to reach the outside and log errors at start)
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--mute-audio", "--remote-debugging-pipe"]
INSTALL_TIMEOUT = 900  # apt-get update + install chromium took 64 s here


def find_chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


def install_chromium() -> tuple[str | None, str]:
    """Chromium's path, installing Debian's package when root with apt-get (what `make browser-deps` does);
    else (None, why it cannot be installed here). An install that fails raises (that is a real failure)."""
    found = find_chromium()
    if found:
        return found, ""
    if os.geteuid() != 0:
        return None, "chromium is not installed and this user is not root (run: sudo apt-get install -y chromium)"
    if not shutil.which("apt-get"):
        return None, "chromium is not installed and there is no apt-get to install it"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    subprocess.run(["apt-get", "update", "-qq"], check=True, timeout=INSTALL_TIMEOUT, env=env, capture_output=True)
    subprocess.run(["apt-get", "install", "-y", "-qq", "chromium"], check=True, timeout=INSTALL_TIMEOUT, env=env,
                   capture_output=True)
    return find_chromium(), "apt-get installed no chromium binary"


@dataclass
class PageReport:
    """What a page load showed: images (src, complete, naturalWidth, naturalHeight) and error lines."""

    images: list[dict[str, Any]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    title: str = ""


class _Pipe:
    """The DevTools protocol over the browser's pipe: send commands, read replies and events with a deadline."""

    def __init__(self, to_browser: int, from_browser: int) -> None:
        self.w, self.r = to_browser, from_browser
        self.buf = b""
        self.next_id = 0
        self.events: list[dict[str, Any]] = []

    def _read_message(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no answer from chromium before the deadline")
            ready, _, _ = select.select([self.r], [], [], left)
            if ready:
                chunk = os.read(self.r, 1 << 16)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe (crashed or exited)")
                self.buf += chunk
        msg, _, self.buf = self.buf.partition(b"\0")
        return json.loads(msg)

    def call(self, method: str, params: dict[str, Any] | None = None, session: str | None = None,
             timeout: float = 20.0) -> dict[str, Any]:
        self.next_id += 1
        msg: dict[str, Any] = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            m = self._read_message(deadline)
            if m.get("id") == self.next_id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)

    def wait_event(self, method: str, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        for i, m in enumerate(self.events):
            if m.get("method") == method:
                return self.events[i]
        while True:
            m = self._read_message(deadline)
            self.events.append(m)
            if m.get("method") == method:
                return m

    def drain(self, seconds: float) -> None:
        """Collect events for a short while (late console messages)."""
        deadline = time.monotonic() + seconds
        try:
            while True:
                self.events.append(self._read_message(deadline))
        except TimeoutError:
            pass


IMAGES_JS = """JSON.stringify({title: document.title, images: Array.from(document.images).map(i => ({
  src: i.getAttribute('src'), complete: i.complete, naturalWidth: i.naturalWidth, naturalHeight: i.naturalHeight}))})"""


def _errors(events: list[dict[str, Any]]) -> list[str]:
    out = []
    for m in events:
        p = m.get("params", {})
        if m.get("method") == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            out.append(f"exception: {d.get('text')} {d.get('exception', {}).get('description', '')}".strip())
        elif m.get("method") == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            out.append("console." + p["type"] + ": " + " ".join(str(a.get("value", a.get("description", "")))
                                                            for a in p.get("args", [])))
        elif m.get("method") == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            e = p["entry"]
            out.append(f"log ({e.get('source')}): {e.get('text')} {e.get('url', '')}".strip())
        elif m.get("method") == "Network.loadingFailed" and not p.get("canceled"):
            out.append(f"request failed: {p.get('errorText')} ({p.get('type')})")
    return out


def _above_9(fd: int) -> int:
    high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return high


def open_page(chromium: str, page: Path, timeout: float = 60.0) -> PageReport:
    """Load `page` (a local file) in a fresh headless Chromium profile, scroll to the end as a reader would,
    and return its images and errors. Raises TimeoutError if the page does not load within `timeout`."""
    profile = tempfile.mkdtemp(prefix="allocgen-chromium-")
    to_r, to_w = os.pipe()
    from_r, from_w = os.pipe()
    to_r, from_w = _above_9(to_r), _above_9(from_w)  # so the shell's dups onto 3 and 4 cannot collide
    # the browser reads commands on fd 3 and writes replies on fd 4
    shell = f"exec 3<&{to_r} 4>&{from_w} {to_r}<&- {from_w}>&-; exec \"$0\" \"$@\""
    proc = subprocess.Popen(["bash", "-c", shell, chromium, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
                            pass_fds=(to_r, from_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    os.close(to_r)
    os.close(from_w)
    try:
        cdp = _Pipe(to_w, from_r)
        deadline = time.monotonic() + timeout
        target = cdp.call("Target.createTarget", {"url": "about:blank"}, timeout=timeout)["targetId"]
        session = cdp.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Runtime", "Log", "Network"):
            cdp.call(f"{domain}.enable", session=session)
        cdp.events.clear()
        cdp.call("Page.navigate", {"url": page.resolve().as_uri()}, session=session)
        cdp.wait_event("Page.loadEventFired", max(1.0, deadline - time.monotonic()))
        cdp.call("Runtime.evaluate", {"expression": "window.scrollTo(0, document.body.scrollHeight)"}, session=session)
        cdp.drain(0.5)
        res = cdp.call("Runtime.evaluate", {"expression": IMAGES_JS, "returnByValue": True}, session=session)
        data = json.loads(res["result"]["value"])
        return PageReport(images=data["images"], errors=_errors(cdp.events), title=data["title"])
    finally:
        for fd in (to_w, from_r):
            os.close(fd)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        shutil.rmtree(profile, ignore_errors=True)
