"""Screenshots of the web viewer in headless Chromium, for ``nox -s screenshots``.

The paper runs and a small sweep's worst runs are replayed to a web-viewer server on
127.0.0.1 (`replay` with ``serve``), and Debian's ``chromium`` (never installed
from here) is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``:
no port is opened). Chromium's own ``--screenshot`` flag captures the WebGL viewer
blank; ``Page.captureScreenshot`` once the plots have drawn works. A page counts as
drawn when the share of strongly coloured pixels (the traces: the grey viewer has
none) is above `MIN_TRACE_SHARE` and stops changing; a page that never gets there
fails the session. Every process started here (the rerun server, chromium) is
stopped however the session ends.

Usage: ``python -m ehvs_analysis.viewer.screenshots --runs RUNS --out DIR``.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from .. import interrupt
from ..errors import EhvsError

__all__ = ["SIZES", "Browser", "main", "receiving", "trace_share"]

SIZES: tuple[tuple[int, int], ...] = ((1280, 720), (1366, 768), (1600, 1000), (1920, 1080))
"""Window sizes (CSS pixels, device scale 1) of every screenshot."""

MIN_TRACE_SHARE = 0.0003
"""Least share of pixels in a controller's colour for a page to show data (a blank or
still loading viewer: 0)."""

PLOT_WIDTH = 0.73
"""Share of the window's width left of the layout's legend strip (0.7 of 2.7 shares)."""

INSTALL_HINT = "chromium not found; install Debian's package first: sudo apt-get install -y chromium"

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
    "--disable-default-apps", "--mute-audio", "--hide-scrollbars",
    # A page busy loading the viewer must neither be throttled nor killed as hung.
    "--disable-hang-monitor", "--disable-renderer-backgrounding",
    "--disable-background-timer-throttling", "--disable-backgrounding-occluded-windows",
    "--disable-breakpad", "--disable-crash-reporter",
)


class ScreenshotError(RuntimeError):
    """The browser could not be started or a page showed no data (one line)."""


def trace_share(png: bytes, colors: Sequence[tuple[int, int, int]] = ()) -> float:
    """Share of a screenshot's pixels within 40 of one of ``colors`` in every channel (the
    controllers' own colours by default: the viewer's interface uses none of them),
    between the viewer's top bar and its time bar, left of the legend strip (`PLOT_WIDTH`:
    its swatches are no data drawn)."""
    import numpy as np
    from PIL import Image

    from .recording import CONTROLLER_COLORS

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)[40:-40]
    rgb = rgb[:, :round(PLOT_WIDTH * rgb.shape[1])]
    hit = np.zeros(rgb.shape[:2], dtype=bool)
    for c in colors or CONTROLLER_COLORS.values():
        hit |= (np.abs(rgb - np.array(c, dtype=np.int16)) <= 40).all(axis=2)
    return float(hit.mean())


def receiving(png: bytes) -> bool:
    """Whether the viewer's top bar shows its latency badge (``73.2 s latency``, right of
    the "Software rasterizer" note, at 215-370 px from the left at every window size): it
    is still receiving the recording, so a capture now misses data."""
    import numpy as np
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    badge = rgb[5:30, 215:370]
    return bool(((badge.max(axis=2) < 170).sum()) > 20)  # text: dark grey on the light bar


class Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (fd 3 in, fd 4 out)."""

    def __init__(self, executable: str, width: int, height: int) -> None:
        self._profile = tempfile.mkdtemp(prefix="ehvs-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def wire() -> None:  # in the child: the protocol's fixed descriptors
            os.dup2(to_child_r, 3)
            os.dup2(from_child_w, 4)

        args = [executable, *CHROMIUM_FLAGS, "--remote-debugging-pipe",
                f"--user-data-dir={self._profile}", f"--window-size={width},{height}",
                "about:blank"]
        self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      stderr=subprocess.DEVNULL, preexec_fn=wire,
                                      start_new_session=True, close_fds=False)
        os.close(to_child_r)
        os.close(from_child_w)
        # A signal to this process stops the browser at once (it has a session of its own).
        self._forget = interrupt.on_interrupt(self._kill)
        self._buf = b""
        self._next_id = 0
        self._session = ""

    def open(self, url: str, width: int, height: int) -> None:
        """Show ``url`` at ``width`` x ``height`` in the browser's own first page."""
        if not self._session:
            targets = self.call("Target.getTargets")["targetInfos"]
            page = next(t["targetId"] for t in targets if t["type"] == "page")
            self._session = self.call("Target.attachToTarget", targetId=page,
                                      flatten=True)["sessionId"]
            self.call("Page.enable", session=True)
        self.call("Emulation.setDeviceMetricsOverride", session=True, width=width,
                  height=height, deviceScaleFactor=1, mobile=False)
        self.call("Page.navigate", session=True, url=url)

    def resize(self, width: int, height: int) -> None:
        """Change the page's window size (the viewer lays itself out again)."""
        self.call("Emulation.setDeviceMetricsOverride", session=True, width=width,
                  height=height, deviceScaleFactor=1, mobile=False)

    def call(self, method: str, *, session: bool = False, timeout_s: float = 60.0,
             **params: object) -> dict:
        """Send one command and wait for its answer (events in between are skipped)."""
        self._next_id += 1
        msg: dict[str, object] = {"id": self._next_id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self._session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buf:
                raw, _, self._buf = self._buf.partition(b"\0")
                answer = json.loads(raw)
                if answer.get("id") == self._next_id:
                    if "error" in answer:
                        raise ScreenshotError(f"chromium: {method}: {answer['error'].get('message')}")
                    return answer.get("result", {})
            if time.monotonic() > deadline or self._proc.poll() is not None:
                raise ScreenshotError(f"chromium did not answer {method} within {timeout_s:g} s")
            import select

            ready, _, _ = select.select([self._from_child], [], [], 0.5)
            if ready:
                chunk = os.read(self._from_child, 1 << 20)
                if not chunk:
                    raise ScreenshotError(f"chromium closed the protocol pipe during {method}")
                self._buf += chunk

    def screenshot(self) -> bytes:
        data = self.call("Page.captureScreenshot", session=True, format="png",
                         timeout_s=240.0)["data"]
        return base64.b64decode(data)

    def _kill(self) -> None:
        if self._proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self._proc.pid, signal.SIGKILL)

    def close(self) -> None:
        self._forget()
        with contextlib.suppress(OSError):
            os.close(self._to_child)
        with contextlib.suppress(OSError):
            os.close(self._from_child)
        if self._proc.poll() is None:
            for sig in (signal.SIGTERM, signal.SIGKILL):
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(self._proc.pid, sig)
                try:
                    self._proc.wait(timeout=5)
                    break
                except subprocess.TimeoutExpired:
                    continue
        shutil.rmtree(self._profile, ignore_errors=True)


def settled_screenshot(browser: Browser, what: str, url: str, timeout_s: float = 600.0,
                       reload_s: float = 360.0) -> bytes:
    """A screenshot once the page shows data (`trace_share` at least `MIN_TRACE_SHARE`),
    no longer receives it (`receiving`) and two captures 3 s apart agree within 3 %; `ScreenshotError` when it shows none
    within ``timeout_s``. A page still without data after ``reload_s`` is loaded again
    (on a loaded machine the web viewer sometimes stays on its welcome page)."""
    start = time.monotonic()
    deadline, reload_at = start + timeout_s, start + reload_s
    share, previous = 0.0, -1.0
    while time.monotonic() < deadline:
        time.sleep(3.0)
        if share < MIN_TRACE_SHARE and time.monotonic() > reload_at:
            browser.call("Page.navigate", session=True, url=url)
            reload_at = time.monotonic() + reload_s
        try:
            png = browser.screenshot()
        except ScreenshotError as exc:
            # A page busy drawing (software WebGL on a loaded machine) may refuse a capture
            # for a while: "Not attached to an active page". Ask again.
            if "Not attached" not in str(exc):
                raise
            continue
        share = trace_share(png)
        if os.environ.get("EHVS_SCREENSHOT_DEBUG"):
            Path(os.environ["EHVS_SCREENSHOT_DEBUG"]).write_bytes(png)
        if receiving(png):
            previous = -1.0
            continue
        if share >= MIN_TRACE_SHARE and abs(share - previous) <= 0.03 * share:
            return png
        previous = share
    raise ScreenshotError(f"{what}: the page shows no data after {timeout_s:g} s "
                          f"(share of trace pixels {share:.5f}, need {MIN_TRACE_SHARE})")


@contextlib.contextmanager
def served(paths: Sequence[Path], port: int, web_port: int) -> Iterator[str]:
    """Replay ``paths`` to a web-viewer server on 127.0.0.1; yield its page; stop it after."""
    from .replay import replay

    result = replay(paths, serve=True, port=port, web_port=web_port)
    try:
        assert result.viewer is not None and result.viewer.web_url
        yield result.viewer.web_url
    finally:
        result.viewer.stop()


def capture(pages: dict[str, list[Path]], out: Path, *, executable: str,
            sizes: Sequence[tuple[int, int]] = SIZES, port: int = 19876,
            web_port: int = 19090) -> list[Path]:
    """Write ``out/NAME-WxH.png`` for each page and size; return the paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, paths in pages.items():
        with served(paths, port, web_port) as url:
            # Loaded once (minutes of software WebGL on a busy machine), then resized: the
            # viewer lays itself out again for each window size, as a user's window would.
            for attempt in range(2):
                browser = Browser(executable, *sizes[0])
                try:
                    for k, (width, height) in enumerate(sizes):
                        if k == 0:
                            browser.open(url, width, height)
                        else:
                            browser.resize(width, height)
                        png = settled_screenshot(browser, f"{name} at {width}x{height}", url)
                        path = out / f"{name}-{width}x{height}.png"
                        path.write_bytes(png)
                        written.append(path)
                        print(f"wrote {path}", flush=True)
                    break
                except ScreenshotError as exc:
                    if attempt == 1:
                        raise
                    print(f"ehvs: {exc}; again in a new browser", file=sys.stderr)
                finally:
                    browser.close()
    return written


SWEEP_SPEC = """\
scenario = "torque-step"
controllers = ["pid", "adaptive-dsc"]
samples = 16
seed = 2311
method = "sobol"

[vary."plant.bulk_modulus_pa"]
dist = "uniform"
low = 2.45e8
high = 4.55e8

[vary."plant.inertia_kg_m2"]
dist = "uniform"
low = 2.7e-3
high = 4.1e-3
"""


def _sweep_worst(work: Path, k: int = 2) -> list[Path]:
    """Run `SWEEP_SPEC` into ``work`` and re-simulate its ``k`` worst rows per controller."""
    spec = work / "sweep.toml"
    spec.write_text(SWEEP_SPEC)
    _ehvs("sweep", str(spec), "--out", str(work / "sweep"), "--workers", "1", "--worst", str(k))
    return sorted((work / "sweep" / "worst").glob("*/*.mcap"))


PAPER = ("pid", "dsc", "adaptive-dsc")
"""The paper's controllers: their torque-step runs are the "paper" page."""


def _paper_with_estimates(source: Path, work: Path) -> list[Path]:
    """Copies of the paper runs of ``source`` in ``work``, each with its Kalman estimates
    (``ehvs estimate``: kf, ekf, ukf), so ``runs/`` is left as it is."""
    work.mkdir(parents=True)
    paths = []
    for c in PAPER:
        path = work / f"{c}.mcap"
        shutil.copyfile(source / f"{c}.mcap", path)
        _ehvs("estimate", str(path))
        paths.append(path)
    return paths


def _ehvs(*args: str) -> None:
    """Run the ``ehvs`` command of this interpreter (its output kept unless it fails)."""
    done = subprocess.run([sys.executable, "-m", "ehvs_analysis", *args], capture_output=True,
                          text=True, stdin=subprocess.DEVNULL)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        raise ScreenshotError(f"ehvs {args[0]} failed ({done.returncode}): {last}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ehvs_analysis.viewer.screenshots")
    parser.add_argument("--runs", default="runs", help="the runs folder of `nox -s simulate`")
    parser.add_argument("--out", default="reports/figures/viewer")
    parser.add_argument("--chromium", default=None, help="the browser (default: chromium on PATH)")
    parser.add_argument("--work", default=None,
                        help="keep the estimated paper runs and the sweep here (reused if there)")
    args = parser.parse_args(argv)
    executable = args.chromium or shutil.which("chromium")
    if executable is None:
        print(f"ehvs: {INSTALL_HINT}", file=sys.stderr)
        return 2
    source = Path(args.runs) / "torque-step"
    missing = [c for c in PAPER if not (source / f"{c}.mcap").is_file()]
    if missing:
        print(f"ehvs: no {', '.join(missing)} run in {source}; run `nox -s simulate` first",
              file=sys.stderr)
        return 2
    # SIGINT, SIGTERM, SIGHUP: the finally blocks stop the rerun server and chromium.
    with interrupt.handling(), tempfile.TemporaryDirectory(prefix="ehvs-screens-") as tmp:
        work = Path(args.work or tmp)
        try:
            paper = sorted((work / "torque-step").glob("*.estimates.mcap"))
            pages = {
                "paper": ([p.with_name(p.name.replace(".estimates", "")) for p in paper]
                          if len(paper) == len(PAPER)
                          else _paper_with_estimates(source, work / "torque-step")),
                "sweep": (sorted((work / "sweep" / "worst").glob("*/*.mcap"))
                          or _sweep_worst(work)),
            }
            capture(pages, Path(args.out), executable=executable)
        except ScreenshotError as exc:
            print(f"ehvs: {exc}", file=sys.stderr)
            return 1
        except EhvsError as exc:  # a port in use, a run file unreadable: one line
            print(f"ehvs: {exc}", file=sys.stderr)
            return 2
        except interrupt.Interrupted as exc:
            return exc.report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
