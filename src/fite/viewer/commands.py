"""browser viewer (viser) of a trained run's animation, a subject's scans or a folder of PLY files

``fite view runs/<name>`` predicts every frame of a motion (default: the subject's test split, with
its scans) and serves them at http://localhost:8080 with a frame slider, play/pause, layer toggles
(scan, base, template, minimal body) and colour by error or by normals. ``fite view data/<subject>``
shows a subject's scans, ``fite view FOLDER`` a folder of PLY point clouds or meshes (``fite animate``'s
output). On a remote machine, forward the port: ``ssh -L 8080:localhost:8080 HOST``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path,
                   help="a run folder (runs/<name>), a subject folder (body.npz) or a folder of .ply files")
    p.add_argument("--subject", help="a run's trained or fitted subject (default: the run's first)")
    p.add_argument("--motion", metavar="FILE|NAME",
                   help="X.bvh (retargeted), X.npz motion or a procedural motion name; default: the test split")
    p.add_argument("--frames", type=int, help="N frames spread over the sequence (default all)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one if taken)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to listen on (default 127.0.0.1; 0.0.0.0 for every interface)")
    p.add_argument("--no-browser", action="store_true", help="do not open a browser tab")


def _can_open_browser() -> bool:
    """A graphical browser can open here (on Linux without a display, webbrowser would start a text one)."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def build_app(args: argparse.Namespace):
    """The :class:`~fite.viewer.app.ViewerApp` of the parsed arguments, not yet started."""
    from fite._util.deps import require
    from fite.errors import ConfigError

    require("viser", feature="the browser viewer (fite view)")  # before minutes of predicting
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}: expected 0 (any free port) to 65535")
    if args.frames is not None and args.frames < 1:
        raise ConfigError(f"--frames {args.frames}: expected a positive frame count")
    from fite.viewer.app import ViewerApp
    from fite.viewer.sources import load_scene

    scene = load_scene(args.path, subject=args.subject, motion=args.motion, frames=args.frames,
                       progress=not getattr(args, "no_progress", False))
    return ViewerApp(scene, host=args.host, port=args.port)


def run(args: argparse.Namespace) -> int:
    app = build_app(args)
    app.run(open_browser=not args.no_browser and _can_open_browser(), echo=lambda m: print(m, flush=True))
    return 0
