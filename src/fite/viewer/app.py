"""The viser server of ``fite view``: a :class:`ViewerApp` shows a
:class:`~fite.viewer.scene.ViewerScene` in the browser, with a frame slider, play/pause and fps,
layer toggles, a colour-mode dropdown and a point-size slider.

Every frame's arrays and colours are computed before the server starts, so moving the slider only
sends arrays. :meth:`ViewerApp.start` serves in viser's background threads and returns (tests drive
it), :meth:`ViewerApp.stop` ends it and :meth:`ViewerApp.run` blocks until Ctrl-C.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from fite._util.deps import require
from fite.viewer.scene import ViewerScene, frame_camera, scene_colors

log = logging.getLogger(__name__)

__all__ = ["ViewerApp", "LAYER_RGB", "point_spacing"]

LAYER_RGB = {  # one colour per fixed-colour layer, uint8 RGB
    "scan": (235, 120, 60),
    "template": (120, 170, 230),
    "body": (200, 190, 170),
    "surface": (170, 200, 230),
}
POINT_SIZE_SPACINGS = 1.5  # default point size, in mean nearest-neighbour spacings of the first frame
BODY_OPACITY = 0.55  # the naked body is drawn see-through so the points inside stay visible
TEMPLATE_GAP = 0.25  # the canonical template stands this many extents beside the box of the frames
MAX_FPS = 60.0


def point_spacing(points: np.ndarray) -> float:
    """Mean distance of each point to its nearest other point: what a splat must cover for the cloud
    to look closed (the framed box's size cannot tell, as a walk's frames spread over metres)."""
    from fite.geometry.knn import KDTree

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) < 2:
        return 0.0
    dist, _ = KDTree(pts).query(pts, k=2)
    return float(np.asarray(dist)[:, 1].mean())


class ViewerApp:
    """A browser viewer of one scene (viser).

    Args:
        scene: what to show.
        host: the interface to listen on (``0.0.0.0``: every interface).
        port: the port; 0 picks a free one; a port in use moves to the next free one (viser).
    """

    def __init__(self, scene: ViewerScene, *, host: str = "127.0.0.1", port: int = 8080) -> None:
        self.scene = scene.validate()
        self.host, self.requested_port = host, port
        self.colors = scene_colors(scene)
        self.camera = frame_camera(scene.points)
        self.server: Any = None
        self.nodes: dict[str, Any] = {}
        self.gui: dict[str, Any] = {}
        self._frame = 0
        self._lock = threading.RLock()
        self._playing = threading.Event()
        self._stopping = threading.Event()
        self._player: threading.Thread | None = None

    # ------------------------------------------------------------------------------ state
    @property
    def frame(self) -> int:
        """The frame on show."""
        return self._frame

    @property
    def port(self) -> int:
        """The port the server listens on (after :meth:`start`)."""
        if self.server is None:
            raise RuntimeError("ViewerApp.port: the server is not started")
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "127.0.0.1", "::", "") else self.host
        return f"http://{host}:{self.port}"

    @property
    def mode(self) -> str:
        """The colour mode on show."""
        return str(self.gui["color"].value)

    # ------------------------------------------------------------------------------ life cycle
    def start(self) -> ViewerApp:
        """Start the server (background threads), add the scene and the controls; returns self."""
        viser = require("viser", feature="the browser viewer (fite view)")
        if self.server is not None:
            return self
        self._stopping.clear()
        self.server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
        try:
            self._build()
        except BaseException:
            self.stop()
            raise
        self._player = threading.Thread(target=self._play_loop, name="fite-view-player", daemon=True)
        self._player.start()
        return self

    def stop(self) -> None:
        """Stop playback and the server (idempotent)."""
        self._stopping.set()
        if self._player is not None:
            self._player.join(timeout=5.0)
            self._player = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    def run(self, *, open_browser: bool = False, echo=log.info) -> None:
        """Start, print the address, optionally open a browser, and serve until Ctrl-C (which returns
        normally: stopping the viewer is its ordinary end)."""
        self.start()
        try:
            echo(f"fite view: {self.scene.title}; open {self.url} (Ctrl-C to stop)")
            if open_browser:
                import webbrowser

                webbrowser.open(self.url)
            while not self._stopping.is_set():
                time.sleep(0.2)
        except KeyboardInterrupt:
            echo("fite view: stopped")
        finally:
            self.stop()

    def __enter__(self) -> ViewerApp:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------------------ frames
    def set_frame(self, t: int) -> None:
        """Show frame ``t`` (clamped to the sequence): every layer's points, colours and meshes."""
        with self._lock:
            t = int(np.clip(t, 0, self.scene.num_frames - 1))
            self._frame = t
            self._show(t)
            if self.gui["frame"].value != t:
                self.gui["frame"].value = t  # the slider follows playback; its callback lands here again

    def _show(self, t: int) -> None:
        s, nodes, mode = self.scene, self.nodes, self.mode
        with self.server.atomic():
            nodes["points"].points = np.asarray(s.points[t], dtype=np.float32)
            nodes["points"].colors = np.ascontiguousarray(self.colors["points"][mode][t])
            if "base" in nodes:
                nodes["base"].points = np.asarray(s.base[t], dtype=np.float32)
                nodes["base"].colors = np.ascontiguousarray(self.colors["base"][mode][t])
            if "scan" in nodes:
                scan = s.scans[t]
                nodes["scan"].points = _nonempty(scan)
            for name, track in (("body", s.body), ("surface", s.surface)):
                if name in nodes:
                    nodes[name].vertices = np.asarray(track.vertices[t], dtype=np.float32)
                    nodes[name].faces = track.faces_at(t)
        self.gui["name"].content = f"**{s.frame_names[t]}** ({t + 1} / {s.num_frames})"

    def _recolor(self) -> None:
        with self._lock, self.server.atomic():
            for layer in ("points", "base"):
                if layer in self.nodes:
                    colors = self.colors[layer][self.mode][self._frame]
                    self.nodes[layer].colors = np.ascontiguousarray(colors)

    def _play_loop(self) -> None:
        """Advance one frame per 1/fps while playing; wraps round at the end."""
        while not self._stopping.is_set():
            if not self._playing.wait(timeout=0.1):
                continue
            t0 = time.perf_counter()
            self.set_frame((self._frame + 1) % self.scene.num_frames)
            fps = float(np.clip(self.gui["fps"].value, 0.1, MAX_FPS))
            self._stopping.wait(max(0.0, 1.0 / fps - (time.perf_counter() - t0)))

    # ------------------------------------------------------------------------------ scene and controls
    def _build(self) -> None:
        s, server, cam, gui = self.scene, self.server, self.camera, self.server.gui
        server.scene.set_up_direction(tuple(float(u) for u in cam.up))
        server.initial_camera.position = tuple(cam.position)
        server.initial_camera.look_at = tuple(cam.look_at)
        server.initial_camera.up = tuple(cam.up)
        size = max(POINT_SIZE_SPACINGS * point_spacing(s.points[0]), 1e-4)
        lo, hi = cam.box
        server.scene.add_grid("/floor", width=3 * cam.extent, height=3 * cam.extent, plane="xz",
                              cell_size=cam.extent / 10, section_size=cam.extent / 2,
                              position=((lo[0] + hi[0]) / 2, lo[1], (lo[2] + hi[2]) / 2))
        modes = s.color_modes
        mode = modes[0]
        add = server.scene.add_point_cloud
        self.nodes["points"] = add("/points", np.asarray(s.points[0], np.float32),
                                   self.colors["points"][mode][0], point_size=size, precision="float32")
        if s.scans is not None:
            self.nodes["scan"] = add("/scan", _nonempty(s.scans[0]), LAYER_RGB["scan"], point_size=size,
                                     precision="float32", visible=False)
        if s.base is not None:
            self.nodes["base"] = add("/base", np.asarray(s.base[0], np.float32),
                                     self.colors["base"][mode][0], point_size=size, precision="float32",
                                     visible=False)
        if s.template is not None:
            tpl = np.asarray(s.template, np.float32)
            beside = hi[0] + TEMPLATE_GAP * cam.extent - tpl[:, 0].min()
            offset = (float(beside), float(lo[1] - tpl[:, 1].min()),
                      float((lo[2] + hi[2]) / 2 - tpl[:, 2].mean()))
            self.nodes["template"] = add("/template", tpl, LAYER_RGB["template"], point_size=size,
                                         precision="float32", position=offset, visible=False)
        if s.body is not None:
            self.nodes["body"] = server.scene.add_mesh_simple(
                "/body", np.asarray(s.body.vertices[0], np.float32), s.body.faces_at(0),
                color=LAYER_RGB["body"], opacity=BODY_OPACITY, side="double", visible=False)
        if s.surface is not None:
            self.nodes["surface"] = server.scene.add_mesh_simple(
                "/surface", np.asarray(s.surface.vertices[0], np.float32), s.surface.faces_at(0),
                color=LAYER_RGB["surface"], side="double", visible=False)

        gui.add_markdown(f"**fite view** · {s.title}")
        self.gui["frame"] = gui.add_slider("frame", min=0, max=max(s.num_frames - 1, 0), step=1,
                                           initial_value=0)
        self.gui["name"] = gui.add_markdown("")
        self.gui["play"] = gui.add_button("Play", hint="play or pause the sequence")
        self.gui["fps"] = gui.add_number("fps", initial_value=float(s.fps), min=0.1, max=MAX_FPS, step=0.5)
        self.gui["color"] = gui.add_dropdown(
            "colour", modes, initial_value=mode,
            hint="normals: n·0.5+0.5; error: distance to the scan, 0–2 cm (viridis); flat: one grey")
        mm = round(size * 1000, 1)
        self.gui["point_size"] = gui.add_slider("point size (mm)", min=max(round(mm / 4, 1), 0.1),
                                                max=max(round(mm * 4, 1), 0.2), step=0.1, initial_value=mm)
        labels = {"points": "points", "scan": "scan", "base": "base (LBS template)",
                  "template": "template (canonical)", "body": "minimal body", "surface": "mesh"}
        for name, node in self.nodes.items():
            box = gui.add_checkbox(labels[name], initial_value=bool(node.visible))
            box.on_update(lambda _, n=node, b=box: setattr(n, "visible", bool(b.value)))
            self.gui[f"show_{name}"] = box

        @self.gui["frame"].on_update
        def _(_event) -> None:
            if int(self.gui["frame"].value) != self._frame:
                self.set_frame(int(self.gui["frame"].value))

        self.gui["play"].on_click(lambda _: self.play(not self._playing.is_set()))

        self.gui["color"].on_update(lambda _: self._recolor())

        @self.gui["point_size"].on_update
        def _(_event) -> None:
            for name, node in self.nodes.items():
                if name not in ("body", "surface"):
                    node.point_size = float(self.gui["point_size"].value) / 1000.0

        self._show(0)

    def play(self, on: bool = True) -> None:
        """Start (or with ``on`` False pause) playback; the play button toggles it."""
        if on:
            self._playing.set()
        else:
            self._playing.clear()
        self.gui["play"].label = "Pause" if on else "Play"

    @property
    def playing(self) -> bool:
        return self._playing.is_set()


def _nonempty(points: np.ndarray | None) -> np.ndarray:
    """(N, 3) float32 points, or one point at the origin for a frame without any (viser needs N ≥ 1)."""
    if points is None or len(points) == 0:
        return np.zeros((1, 3), np.float32)
    return np.asarray(points, dtype=np.float32)
