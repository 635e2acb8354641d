"""Screenshots a valhil recording in a headless Rerun viewer, and checks such a screenshot.

    python screenshot.py shot  RERUN RUN.rrd OUT.png [--size 1600x1000] [--timeout 180]
                               [--blueprint LAYOUT.rbl]
    python screenshot.py check OUT.png [--size 1600x1000]

`shot` starts `RERUN --headless` (rerun's offscreen viewer: no X server, only a Vulkan
adapter, e.g. Mesa's lavapipe) on a free port with the recording, asks it for a screenshot
through the SDK's `ViewerClient` every two seconds, and keeps the first one that equals the
two before it: the viewer has then ingested the whole file and the time cursor has come to rest
at its end, so the picture does not depend on how fast this machine is. `check` asserts that
a PNG has the size asked for and is not blank. Needs rerun-sdk (and Pillow, which rerun-sdk
depends on): run it with the Python next to the `rerun` CLI.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from PIL import Image


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, proc: subprocess.Popen, deadline: float) -> None:
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"screenshot: the viewer exited early (status {proc.returncode})")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    sys.exit(f"screenshot: the viewer did not open port {port} in time")


def read_rgb(path: Path) -> bytes:
    """The pixels of a PNG the viewer is writing: it answers the request before the file is
    complete, so read until it decodes."""
    for _ in range(100):
        try:
            with Image.open(path) as im:
                return im.convert("RGB").tobytes()
        except (OSError, SyntaxError):
            time.sleep(0.1)
    sys.exit(f"screenshot: the viewer wrote no readable {path}")


def shot(rerun: str, rrd: Path, out: Path, size: str, timeout: float, blueprint: Path | None) -> None:
    from rerun.experimental import ViewerClient

    port = free_port()
    # RUST_LOG=error: the viewer shows its log messages (renderer, port, "loading …") as
    # toasts over the views; without them the picture is the layout alone.
    env = dict(os.environ, RUST_LOG="error")
    # A home of its own: the viewer restores the layout it last showed for an application id
    # (~/.local/share/rerun/blueprints/valhil.rbl) and keeps its settings and analytics in
    # ~/.config/rerun; the picture must depend on the recording alone, and a test must not
    # write into the user's home.
    viewer_home = tempfile.TemporaryDirectory(prefix="valhil-viewer-home.")
    env["XDG_DATA_HOME"] = os.path.join(viewer_home.name, "data")
    env["XDG_CONFIG_HOME"] = os.path.join(viewer_home.name, "config")
    env["XDG_CACHE_HOME"] = os.path.join(viewer_home.name, "cache")
    args = [rerun, "--headless", "--renderer", "vulkan", "--window-size", size]
    args += ["--port", str(port), "--hide-welcome-screen", str(rrd)]
    if blueprint:
        args.append(str(blueprint))  # an .rbl of application id `valhil` replaces the layout
    log = tempfile.TemporaryFile()
    # Own process group: the pip `rerun` is a shim that runs the viewer as its child.
    proc = subprocess.Popen(args, env=env, stdout=log, stderr=log, start_new_session=True)
    t0 = time.monotonic()
    deadline = t0 + timeout
    try:
        wait_port(port, proc, deadline)
        client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        with tempfile.TemporaryDirectory() as tmp:
            prev, same = None, 0
            for i in range(10_000):
                if time.monotonic() > deadline:
                    sys.exit(f"screenshot: the picture did not settle in {timeout:.0f} s")
                time.sleep(2.0)
                path = Path(tmp) / f"{i}.png"
                client.save_screenshot(str(path))
                pixels = read_rgb(path)
                same = same + 1 if pixels == prev else 0
                if same == 2:
                    break
                prev = pixels
            # Palette-quantised: a UI of flat colours keeps its look at a third of the bytes.
            with Image.open(path) as im:
                im.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(
                    out, optimize=True
                )
        print(f"screenshot: {out} ({out.stat().st_size // 1024} KiB) after {time.monotonic() - t0:.1f} s")
    except BaseException:
        log.seek(0)
        sys.stderr.write(log.read().decode(errors="replace")[-4000:])
        raise
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        viewer_home.cleanup()


def check(png: Path, size: str) -> None:
    want = tuple(int(v) for v in size.split("x"))
    with Image.open(png) as im:
        assert im.format == "PNG", f"{png}: {im.format}, not a PNG"
        assert im.size == want, f"{png}: {im.size[0]}x{im.size[1]}, expected {size}"
        rgb = im.convert("RGB")
    # Blank (a black or single-colour frame, a crashed renderer) vs a laid-out viewer:
    # the viewer draws text, plot lines, a grid and a 3D scene, hundreds of colours, and far
    # from all of it the background's colour.
    colours = rgb.getcolors(maxcolors=1 << 24) or []
    background = max(colours)[1]
    n = want[0] * want[1]
    other = sum(c for c, rgb_ in colours if rgb_ != background) / n
    # Lines of text are where neighbouring pixels differ strongly: count them on a grid.
    px = rgb.load()
    edges = sum(
        1
        for y in range(0, want[1], 4)
        for x in range(1, want[0], 4)
        if sum(abs(a - b) for a, b in zip(px[x, y], px[x - 1, y])) > 150
    )
    print(
        f"check: {png}: {want[0]}x{want[1]}, {len(colours)} colours, "
        f"{other:.0%} not background {background}, {edges} sharp edges on a 4-px grid"
    )
    assert len(colours) >= 64, f"{png}: only {len(colours)} colours: blank?"
    assert other >= 0.25, f"{png}: {other:.0%} of the pixels differ from the background: blank?"
    assert edges >= 500, f"{png}: {edges} sharp edges: no text or lines drawn?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("shot")
    s.add_argument("rerun")
    s.add_argument("rrd", type=Path)
    s.add_argument("out", type=Path)
    s.add_argument("--size", default="1600x1000")
    s.add_argument("--timeout", type=float, default=180.0)
    s.add_argument("--blueprint", type=Path, help="an .rbl layout instead of the recording's")
    c = sub.add_parser("check")
    c.add_argument("png", type=Path)
    c.add_argument("--size", default="1600x1000")
    a = ap.parse_args()
    if a.cmd == "shot":
        shot(a.rerun, a.rrd, a.out, a.size, a.timeout, a.blueprint)
    else:
        check(a.png, a.size)


if __name__ == "__main__":
    main()
