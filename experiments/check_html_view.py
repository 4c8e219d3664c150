"""Opens occjax's 3D view in a real headless browser and checks that it drew its traces.

    python experiments/check_html_view.py [--kitti ROOT] [--frame ID] [--out DIR] [--no-synthetic]

Writes the page of a real KITTI frame (``python -m occjax.inspect ROOT --frames ID --html``, the
command a user runs) and of a one-frame synthetic scene with its exact terrain, loads each in
headless Chromium (``chromium`` on PATH, or ``$CHROME``), and checks, per page:

* the DOM after plotly ran (``--dump-dom``): as many traces laid out as the page holds
  (``data-occjax-traces``, set by the page once plotly has drawn), a 3D scene with a WebGL
  context (``data-occjax-webgl``), one legend entry per non-empty trace, named as in the page;
* a screenshot (kept in DIR as ``<page>.png``, to look at): the scene is not blank, and pixels
  of the measured, obstacle-occluded and self-occluded colours are there where the page has
  such points.

Prints one JSON line per page and exits 1 when a check fails, 2 when no browser is found.
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "chrome")
# software WebGL (SwiftShader): the page draws without a GPU
BROWSER_FLAGS = ("--headless", "--no-sandbox", "--use-angle=swiftshader",
                 "--enable-unsafe-swiftshader", "--hide-scrollbars", "--window-size=1600,1000")
POINT_COLOURS = {"measured": "#1f77b4", "obstacle-occluded": "#d62728",
                 "self-occluded": "#ff9f1c"}  # occjax.view3d.COLOURS
_NEW_PLOT = re.compile(r'Plotly\.newPlot\(\s*"occjax-view"\s*,')


def find_browser() -> str | None:
    """The headless browser to use: ``$CHROME``, else the first of BROWSERS on PATH."""
    if os.environ.get("CHROME"):
        return os.environ["CHROME"]
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def _typed(value):
    """plotly's typed arrays ({"dtype", "bdata", "shape"}) as NumPy arrays, recursively."""
    if isinstance(value, dict):
        if "bdata" in value and "dtype" in value:
            arr = np.frombuffer(base64.b64decode(value["bdata"]), np.dtype(value["dtype"]))
            shape = value.get("shape")
            return arr.reshape([int(s) for s in shape.split(",")]) if shape else arr
        return {k: _typed(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_typed(v) for v in value]
    return value


def page_figure(text: str) -> tuple[list[dict], dict]:
    """(traces, layout) of an occjax view page, read from its ``Plotly.newPlot`` call (typed
    arrays decoded to NumPy)."""
    match = _NEW_PLOT.search(text)
    if match is None:
        raise ValueError("no Plotly.newPlot(\"occjax-view\", ...) call in the page")
    decoder, pos = json.JSONDecoder(), match.end()
    values = []
    for _ in range(2):
        while text[pos] in " \n\t,":
            pos += 1
        value, pos = decoder.raw_decode(text, pos)
        values.append(value)
    return _typed(values[0]), values[1]


def _count(trace: dict) -> int:
    x = trace.get("x")
    return 0 if x is None else len(x)


def dump_dom(browser: str, page: Path, wait_ms: int = 20000, timeout_s: float = 300) -> str:
    """The page's DOM after its scripts ran (``wait_ms`` of virtual time)."""
    out = subprocess.run([browser, *BROWSER_FLAGS, f"--virtual-time-budget={wait_ms}",
                          "--dump-dom", page.resolve().as_uri()],
                         capture_output=True, text=True, timeout=timeout_s, check=True)
    return out.stdout


def screenshot(browser: str, page: Path, png: Path, wait_ms: int = 20000,
               timeout_s: float = 300) -> np.ndarray:
    """(H, W, 3) f32 RGB in [0, 1] of the rendered page, also written to ``png``."""
    import matplotlib.image

    subprocess.run([browser, *BROWSER_FLAGS, f"--virtual-time-budget={wait_ms}",
                    f"--screenshot={png.resolve()}", page.resolve().as_uri()],
                   capture_output=True, timeout=timeout_s, check=True)
    return np.asarray(matplotlib.image.imread(png), np.float32)[..., :3]


def check_dom(dom: str, traces: list[dict]) -> list[str]:
    """Problems of the rendered DOM against the page's traces (empty: rendered)."""
    problems = []
    drawn = re.search(r'data-occjax-traces="(\d+)"', dom)
    if drawn is None:
        problems.append("plotly did not finish drawing (no data-occjax-traces on <body>)")
    elif int(drawn.group(1)) != len(traces):
        problems.append(f"plotly laid out {drawn.group(1)} traces, the page holds {len(traces)}")
    if 'data-occjax-webgl="yes"' not in dom:
        problems.append("the 3D scene has no WebGL context")
    if "<canvas" not in dom:
        problems.append("no <canvas> in the page")
    shown = {html.unescape(m.group(1))
             for m in re.finditer(r'class="legendtext"[^>]*data-unformatted="([^"]*)"', dom)}
    expected = {t["name"] for t in traces if t["type"] == "surface" or _count(t) > 0}
    missing = sorted(expected - shown)
    if missing:
        problems.append(f"legend entries missing: {missing[:5]} ({len(missing)})")
    return problems


def _near(image: np.ndarray, colour: str, tol: float = 0.12) -> int:
    rgb = np.array([int(colour[i:i + 2], 16) for i in (1, 3, 5)], np.float32) / 255
    return int((np.abs(image - rgb).max(axis=-1) < tol).sum())


def check_screenshot(image: np.ndarray, traces: list[dict]) -> tuple[list[str], dict]:
    """Problems of the screenshot (empty: drawn) and its pixel counts per point colour."""
    problems = []
    scene = image[60:-60, : int(image.shape[1] * 0.8)]  # left of the legend, below the title
    non_white = float((scene.min(axis=-1) < 0.97).mean())
    counts = {kind: _near(scene, colour) for kind, colour in POINT_COLOURS.items()}
    if non_white < 0.2:
        problems.append(f"the scene is nearly blank ({non_white:.0%} non-white pixels)")
    for kind, n in counts.items():
        has_points = any(t.get("meta", {}).get("kind") == kind and _count(t) > 0 for t in traces)
        if has_points and n < 20:
            problems.append(f"no {kind} pixels in the screenshot ({n})")
    return problems, {"non_white_share": round(non_white, 3), **counts}


def check_page(browser: str, page: Path, png: Path | None = None) -> dict:
    """Renders ``page`` and checks it; {"page", "traces", "problems", ...}."""
    traces, _ = page_figure(page.read_text())
    problems = check_dom(dump_dom(browser, page), traces)
    report = {"page": str(page), "traces": len(traces)}
    if png is not None:
        shot_problems, pixels = check_screenshot(screenshot(browser, page, png), traces)
        problems += shot_problems
        report.update(screenshot=str(png), pixels=pixels)
    report["problems"] = problems
    return report


def _write_page(root: Path, frame: str, page: Path) -> None:
    subprocess.run([sys.executable, "-m", "occjax.inspect", str(root), "--frames", frame,
                    "--html", str(page)], check=True, stdout=subprocess.DEVNULL)


def main(argv=None) -> int:
    repo = Path(__file__).resolve().parents[1]
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kitti", type=Path, default=repo.parent / "shared" / "kitti")
    parser.add_argument("--frame", default="10")
    parser.add_argument("--out", type=Path, default=None, help="pages and screenshots (default: "
                        "a temporary folder)")
    parser.add_argument("--no-synthetic", action="store_true")
    args = parser.parse_args(argv)
    browser = find_browser()
    if browser is None:
        print(f"error: no headless browser found ({', '.join(BROWSERS)} or $CHROME); on Debian: "
              "apt-get install chromium", file=sys.stderr)
        return 2
    out = args.out or Path(tempfile.mkdtemp(prefix="occjax-view-"))
    out.mkdir(parents=True, exist_ok=True)
    pages = []
    if (args.kitti / "training" / "velodyne").is_dir():
        pages.append((args.kitti, args.frame, out / f"kitti_{args.frame}.html"))
    else:
        print(f"no KITTI frames at {args.kitti}: the real page is not checked", file=sys.stderr)
    if not args.no_synthetic:
        from occjax.synthetic.generate import generate_dataset

        synthetic = generate_dataset(out / "synthetic", 1, 7, progress=False, workers=1)
        pages.append((synthetic, "0", out / "synthetic_0.html"))
    failed = False
    for root, frame, page in pages:
        _write_page(root, frame, page)
        report = check_page(browser, page, page.with_suffix(".png"))
        failed |= bool(report["problems"])
        print(json.dumps(report), flush=True)
    return 1 if failed or not pages else 0


if __name__ == "__main__":
    sys.exit(main())
