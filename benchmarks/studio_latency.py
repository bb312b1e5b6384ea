"""Latency of `facegen studio`: a drag's release to the edited mesh on screen, measured in the page.

    .venv/bin/python benchmarks/studio_latency.py [--model shape-ict] [--drags 20] \
        [--out benchmarks/results/studio_latency.json]

Starts the studio on a free port (face 0 of seed 3, the default edit options), opens the page in
headless Chromium (Debian's chromium through Playwright, as tests/test_studio.py does) and makes
``--drags`` mouse drags of landmarks (mirrored where they have a mirror), undoing each so every
drag edits the same face. The page records, per drag, from ``performance.now()`` at the release
(facegen/studio/static/studio.js, ``sendEdit``): ``response_ms`` (the request until the binary
frame is read), ``server_ms`` (the server's time answering it, its Server-Timing header),
``solver_ms`` (of which ``facegen.shape.edit.edit``), ``apply_ms`` and ``render_ms`` (the page
reading the frame and issuing the draw calls), ``drawn_ms`` (the GPU has executed them: a 1-pixel
``readPixels`` returns), ``first_frame_ms`` (the next animation frame begins: the one that takes the
drawn canvas to the compositor) and ``total_ms``: the animation frame after that one begins, when
the frame with the new mesh has gone to the screen. The issue's target is a median ``total_ms`` of
at most 100 ms. (Until 2026-12-18 the page took ``total_ms`` at the animation frame in which it
issued the draw calls; with SwiftShader that came before the GPU had drawn anything: see
docs/studio.md, Latency.)
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import time
from pathlib import Path

from common import machine_info, summary_ms, write_result  # noqa: E402

from facegen.studio.launch import open_session
from facegen.studio.server import make_server, serve_in_thread

# what the page records per drag besides total_ms (see the docstring)
PARTS = ("response_ms", "server_ms", "solver_ms", "apply_ms", "render_ms", "drawn_ms", "first_frame_ms")
# (landmark, pixels right, pixels up): short drags, as an artist's
DRAGS = [("mouth_corner_left", 20, 8), ("nostril_left_outer", 18, 0), ("eye_left_outer_corner", 0, 16),
         ("chin", 0, -20), ("lip_lower_middle", 0, -14)]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="shape model name or folder (default shape-ict)")
    ap.add_argument("--drags", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/studio_latency.json"))
    ap.add_argument("--src", default=None, help="ICT-FaceKit folder")
    ap.add_argument("--screenshot", type=Path, help="after the timed drags, make one more (kept) and save the "
                    "page as this PNG (docs/studio.png)")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        raise SystemExit("no chromium on PATH (apt-get install chromium)")
    load0 = os.getloadavg()
    session = open_session(None, base={"seed": 3}, model=args.model, src=args.src)
    server = make_server(session, "127.0.0.1", 0)
    serve_in_thread(server)
    t = session.template
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=exe,
                                        args=["--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1100, "height": 760})
            page.goto(server.url)
            page.wait_for_function("window.studio && window.studio.ready", timeout=60_000)
            for k in range(args.drags):
                name, dx, dy = DRAGS[k % len(DRAGS)]
                v = t.landmarks[name]
                mirrored = t.mirror is not None and int(t.mirror[v]) != v
                xy = page.evaluate(f"studio.screenOf({v})")
                page.mouse.click(xy["x"], xy["y"])
                page.set_checked("#symmetric", mirrored)
                page.mouse.move(xy["x"], xy["y"])
                page.mouse.down()
                for s in range(1, 5):
                    page.mouse.move(xy["x"] + dx * s / 4, xy["y"] - dy * s / 4)
                page.mouse.up()
                try:
                    page.wait_for_function(f"studio.latencies.length === {k + 1} || "
                                           "document.querySelector('#message').className === 'error'", timeout=60_000)
                except Exception:
                    pass
                if page.evaluate("studio.latencies.length") != k + 1:
                    raise SystemExit(f"drag {k} of {name} made no edit: {page.locator('#message').inner_text()!r}, "
                                     f"{page.evaluate('[studio.selected, studio.busy, studio.state.undo]')}")
                page.click("#undo")
                page.wait_for_function("studio.state.undo === 0 && !studio.busy")
            samples = page.evaluate("studio.latencies")
            gl = page.evaluate("studio.gl")
            if args.screenshot:
                v = t.landmarks["nostril_left_outer"]
                xy = page.evaluate(f"studio.screenOf({v})")
                page.mouse.click(xy["x"], xy["y"])
                page.set_checked("#symmetric", True)
                page.mouse.move(xy["x"], xy["y"])
                page.mouse.down()
                page.mouse.move(xy["x"] + 14, xy["y"] - 4, steps=4)
                page.mouse.up()
                page.wait_for_function(f"studio.latencies.length === {len(samples) + 1}", timeout=120_000)
                xy = page.evaluate(f"studio.screenOf({v})")  # where the edit moved it
                for s in (1, 2):  # hover: the landmark's name beside the cursor
                    page.mouse.move(xy["x"] + s, xy["y"] + 1)
                    page.wait_for_timeout(300)
                page.screenshot(path=str(args.screenshot))
            browser.close()
    finally:
        server.shutdown()
        server.server_close()
    total = [s["total_ms"] for s in samples]
    parts = {k.removesuffix("_ms"): summary_ms([s[k] for s in samples]) for k in PARTS if all(
        s.get(k) is not None for s in samples)}
    result = {
        "what": "drag release to the edited mesh on screen, measured in the page (performance.now at "
                "the second requestAnimationFrame callback after the GPU has drawn the mesh, a 1-pixel "
                "readPixels: the first frame begun after the frame that shows it)",
        "face": "seed 3 index 0", "model": str(session.models.shape.source), "drags": len(samples),
        "gl": gl,
        "total": summary_ms(total),
        **parts,
        "page_and_transfer_ms_median": round(statistics.median(s["total_ms"] - s["solver_ms"] for s in samples), 2),
        "after_response_ms_median": round(statistics.median(s["total_ms"] - s["response_ms"] for s in samples), 2),
        "target_median_ms": 100, "met": statistics.median(total) <= 100,
        "samples": [{k: None if v is None else round(v, 2) for k, v in s.items()} for s in samples],
        **machine_info(1, load0, os.getloadavg(), "the studio computes each edit on one torch thread and one "
                       "BLAS thread, as `facegen edit` does (same bits); headless Chromium with SwiftShader"),
        "measured": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    write_result(args.out, result)
    print(f"median drag release -> mesh on screen {result['total']['median_ms']} ms (solver "
          f"{result['solver']['median_ms']} ms) over {len(samples)} drags; wrote {args.out}")


if __name__ == "__main__":
    main()
