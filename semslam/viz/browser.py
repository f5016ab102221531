"""Look at a recording as a person does: rerun's web viewer, served on 127.0.0.1, in headless
Chromium (SwiftShader WebGL), driven through chromedriver's WebDriver HTTP API (plain ``urllib``,
no browser-automation package), with screenshots taken until the view has loaded.

``python -m semslam.viz.browser RECORDING.rrd --out shot.png`` prints how long the recording took
to open and what the screenshot shows (see ``check_screenshot``); ``tests/viz`` runs it on a short
recording. Needs Debian's ``chromium`` and ``chromium-driver`` (``tools/install.sh --test``).
This module does not import rerun-sdk: it runs the ``rerun`` executable.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

#: Chromium flags for a headless, offline, software-WebGL browser
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader", "--use-angle=swiftshader")
WINDOW = (1600, 900)


def find_browser() -> Optional[Tuple[str, str]]:
    """``(chromium, chromedriver)`` executables, or None when either is missing."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    driver = shutil.which("chromedriver")
    return (chromium, driver) if chromium and driver else None


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout_s: float) -> bool:
    """True once something accepts connections on 127.0.0.1:``port``, False after ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.1)
    return False


def _stop(proc: Optional[subprocess.Popen]) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class WebDriver:
    """The few WebDriver calls needed here, on a chromedriver child listening on 127.0.0.1."""

    def __init__(self, chromium: str, chromedriver: str, window: Tuple[int, int] = WINDOW) -> None:
        self.port = free_port()
        self.profile = tempfile.mkdtemp(prefix="semslam-chromium-")
        self.proc = subprocess.Popen([chromedriver, f"--port={self.port}", "--allowed-ips=127.0.0.1"],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.session: Optional[str] = None
        if not wait_port(self.port, 20):
            self.close()
            raise RuntimeError("chromedriver did not start")
        args = [*CHROMIUM_ARGS, f"--window-size={window[0]},{window[1]}", f"--user-data-dir={self.profile}"]
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome",
                                                 "goog:chromeOptions": {"binary": chromium, "args": args}}}}
        self.session = self._call("POST", "/session", caps)["sessionId"]

    def _call(self, method: str, path: str, body: Optional[dict] = None, timeout_s: float = 60.0):
        data = json.dumps(body).encode() if body is not None else None
        req = urllib.request.Request(f"http://127.0.0.1:{self.port}{path}", data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as r:
                reply = json.loads(r.read())
        except urllib.error.HTTPError as e:  # WebDriver errors come as JSON with a message
            raise RuntimeError(f"chromedriver {method} {path}: {e.read()[:500].decode(errors='replace')}") from None
        return reply.get("value", reply)

    def get(self, url: str) -> None:
        self._call("POST", f"/session/{self.session}/url", {"url": url}, timeout_s=120)

    def screenshot(self) -> bytes:
        return base64.b64decode(self._call("GET", f"/session/{self.session}/screenshot", timeout_s=120))

    def close(self) -> None:
        try:
            if self.session is not None:
                self._call("DELETE", f"/session/{self.session}", timeout_s=20)
        except OSError:
            pass
        finally:
            self.session = None
            _stop(self.proc)
            shutil.rmtree(self.profile, ignore_errors=True)


def serve_recording(rrd: Path, rerun_exe: str, grpc_port: int, web_port: int) -> Tuple[subprocess.Popen, str]:
    """``rerun --serve-web --bind 127.0.0.1 RRD``: the recording over gRPC and the web viewer over
    HTTP; returns the child and the URL a browser opens."""
    proc = subprocess.Popen([rerun_exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                             "--web-viewer-port", str(web_port), str(rrd)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if not (wait_port(web_port, 30) and wait_port(grpc_port, 30)):
        _stop(proc)
        raise RuntimeError("rerun --serve-web did not start")
    grpc = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return proc, f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"


# --- what a screenshot shows ---------------------------------------------------------------------
# Panels of the layout (semslam.viz.blueprint) as fractions of the viewport (x0, y0, x1, y1): the
# 3D world on the left 3/5, on the right three rows (camera images, network previews, plots/log),
# each of three panels. The margins keep clear of title bars and borders.
_TOP, _BOTTOM = 0.06, 0.97  # below rerun's top bar, above the collapsed time panel


def _panels() -> Dict[str, Tuple[float, float, float, float]]:
    h = _BOTTOM - _TOP
    out = {"world": (0.02, _TOP + 0.06, 0.58, _BOTTOM - 0.03)}
    x0, w = 0.605, 0.39
    for r, row in enumerate(("camera", "network")):
        for c, ch in enumerate(("rgb", "depth", "semantic")):
            out[f"{row} {ch}"] = (x0 + w * c / 3 + 0.01, _TOP + h * r / 3 + 0.05,
                                  x0 + w * (c + 1) / 3 - 0.01, _TOP + h * (r + 1) / 3 - 0.02)
    return out


PANELS = _panels()


#: a panel with this many distinct colours shows more than text or lines of one colour
MANY_COLOURS = 256


@dataclass
class PanelLook:
    """How much a panel shows: ``colours`` distinct colours (6-bit per channel) and ``busy`` the share
    of its pixels that differ from the panel's most common colour (its background)."""

    colours: int
    busy: float

    @property
    def filled(self) -> bool:
        # an empty panel ("No data available", a blank view, a 3D view's bare grid) is its background
        # and one colour of lines or text: a few per cent of its pixels off the background, in fewer
        # than MANY_COLOURS shades (the blends of two colours are at most 64 per 6-bit channel). A
        # label image has few colours but covers the panel; a 3D scene seen from afar covers little
        # of it, in thousands of colours. A label image is drawn in its few class colours without
        # blending: two besides the background are enough (one flat block could be a placeholder)
        return self.colours >= 3 and (self.busy >= 0.15 or (self.colours >= MANY_COLOURS and self.busy >= 0.05))


def look(image: np.ndarray, box: Tuple[float, float, float, float]) -> PanelLook:
    """``PanelLook`` of the fractional ``box`` of an ``(H, W, 3) uint8`` screenshot."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = box
    crop = image[int(y0 * h):int(y1 * h), int(x0 * w):int(x1 * w), :3].reshape(-1, 3)
    q = (crop >> 2).astype(np.int32)
    codes = (q[:, 0] << 12) | (q[:, 1] << 6) | q[:, 2]
    values, counts = np.unique(codes, return_counts=True)
    background = values[np.argmax(counts)]
    return PanelLook(colours=int(len(values)), busy=float(np.mean(codes != background)))


def check_screenshot(png: bytes) -> Dict[str, PanelLook]:
    """Panel name -> ``PanelLook`` of a screenshot of the layout (``PANELS``)."""
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    return {name: look(image, box) for name, box in PANELS.items()}


@dataclass
class OpenResult:
    """``seconds``: from navigation to the first screenshot with every panel filled (None: never in
    the time given); ``panels``: the last screenshot's ``PanelLook``s; ``shots``: (seconds, all filled)."""

    seconds: Optional[float]
    panels: Dict[str, PanelLook]
    shots: List[Tuple[float, bool]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.seconds is not None


def open_recording(rrd: Path, out_png: Path, *, rerun_exe: Optional[str] = None, timeout_s: float = 90.0,
                   every_s: float = 2.0, settle_shots: int = 1, window: Tuple[int, int] = WINDOW) -> OpenResult:
    """Serve ``rrd``, open it in headless Chromium and take a screenshot every ``every_s`` seconds
    until every panel of ``PANELS`` is filled (then ``settle_shots`` more, so a still-loading view
    is not taken for the final one) or ``timeout_s`` passes; the last screenshot goes to ``out_png``."""
    browser = find_browser()
    if browser is None:
        raise RuntimeError("chromium and chromedriver are not installed (tools/install.sh --test)")
    if rerun_exe is None:
        from semslam.viz.viewer import rerun_cli_binary  # imports rerun-sdk: only here

        rerun_exe = str(rerun_cli_binary())
    server, url = serve_recording(Path(rrd), rerun_exe, free_port(), free_port())
    driver = None
    try:
        driver = WebDriver(*browser, window=window)
        t0 = time.monotonic()
        driver.get(url)
        seconds, shots, left = None, [], settle_shots
        png, panels = None, {}
        while True:
            try:
                png = driver.screenshot()
            except RuntimeError as e:  # the page is busy loading: chromedriver gives up after 10 s
                if "timeout" not in str(e) or time.monotonic() - t0 > timeout_s:
                    raise
                shots.append((round(time.monotonic() - t0, 1), False))
                continue
            now = time.monotonic() - t0
            panels = check_screenshot(png)
            filled = all(p.filled for p in panels.values())
            shots.append((round(now, 1), filled))
            if filled and seconds is None:
                seconds = now
            if seconds is not None and (left <= 0 or not filled):
                break
            if seconds is not None:
                left -= 1
            if now > timeout_s:
                break
            time.sleep(every_s)
        Path(out_png).write_bytes(png)
        if seconds is not None and not filled:  # it emptied again: not loaded after all
            seconds = None
        return OpenResult(seconds=seconds, panels=panels, shots=shots)
    finally:
        if driver is not None:
            driver.close()
        _stop(server)


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording", type=Path)
    ap.add_argument("--out", type=Path, default=Path("screenshot.png"))
    ap.add_argument("--timeout", type=float, default=90.0)
    args = ap.parse_args(argv)
    res = open_recording(args.recording, args.out, timeout_s=args.timeout)
    for name, p in res.panels.items():
        print(f"{name:18s} {'filled' if p.filled else 'EMPTY':7s} colours {p.colours:6d} busy {p.busy:.2f}")
    print(f"screenshots (s, all filled): {res.shots}")
    print(f"opened in {res.seconds:.1f} s" if res.ok else f"not loaded within {args.timeout:g} s", f"-> {args.out}")
    return 0 if res.ok else 1


if __name__ == "__main__":
    sys.exit(main())
