"""What ``fite view`` shows, as plain arrays: per-frame points, the optional layers beside them, the
colours of every colour mode and a camera that frames the body. No viser and no CLI: the tests
build scenes from arrays.

World frame, metres; fite's canonical frame has Y up and the body's front along +Z
(:mod:`fite.viz.camera`), so the camera looks at the front, Y up. Frames may hold different numbers
of points (a folder of Poisson meshes); a prediction's frames are views of one (T, N, 3) array.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fite.errors import ConfigError, ShapeError

__all__ = ["UP", "COLOR_MODES", "MeshTrack", "ViewerScene", "CameraPose", "frame_colors", "to_uint8",
           "normal_colors", "scene_colors", "frame_camera", "spread_indices"]

UP = (0.0, 1.0, 0.0)
"""The body's up axis in fite's canonical frame."""
COLOR_MODES = ("normals", "error", "flat")
"""Colour modes of the animated points: normals as colours, distance to the scan, one colour."""
FLAT_RGB = (0.62, 0.64, 0.70)  # points drawn where a mode has nothing to show (no normals, no scan)
CAMERA_FOV = 75.0 * math.pi / 180.0  # viser's (three.js) default vertical field of view
CAMERA_MARGIN = 1.35  # the body's height fills 1 / CAMERA_MARGIN of the picture
CAMERA_AZIMUTH_DEG = 20.0  # a little to the body's left of straight ahead, so depth reads
CAMERA_LIFT = 0.1  # camera height above the box centre, in box heights
MIN_EXTENT_M = 1e-3  # a framing of a single point still gets a finite distance


@dataclass(frozen=True)
class MeshTrack:
    """A triangle mesh per frame (the posed naked body, or a folder's meshes), world frame, metres.

    Attributes:
        vertices: per frame (V_t, 3) float32 vertices.
        faces: per frame (F_t, 3) int faces, or one (F, 3) array shared by every frame.
    """

    vertices: Sequence[np.ndarray]
    faces: Sequence[np.ndarray] | np.ndarray

    def faces_at(self, t: int) -> np.ndarray:
        """(F, 3) uint32 faces of frame ``t`` (viser's dtype)."""
        f = self.faces if isinstance(self.faces, np.ndarray) else self.faces[t]
        return np.asarray(f, dtype=np.uint32)


@dataclass(frozen=True)
class ViewerScene:
    """Everything the viewer shows, frame by frame, world frame, metres.

    Attributes:
        title: one line over the controls (the run and subject, or the folder).
        frame_names: T names, shown beside the slider.
        fps: playback rate of the play button.
        points: per frame (N_t, 3) float32 animated points (the avatar's prediction, a scan, a PLY).
        normals: per frame (N_t, 3) float32 unit normals of ``points``, None for a frame without them;
            or None for all frames.
        scans: per frame (M_t, 3) float32 ground-truth scan points, None for a frame without a scan;
            or None (no scans: the "error" mode and the scan toggle are left out).
        base: per frame (N_t, 3) float32 base output (LBS-posed template), or None.
        base_normals: per frame (N_t, 3) float32 normals of ``base``, or None.
        template: (N, 3) float32 canonical template points (drawn beside the body), or None.
        body: the posed naked body per frame, or None.
        surface: the frames' own meshes (a folder of PLY meshes), or None.
    """

    title: str
    frame_names: tuple[str, ...]
    fps: float
    points: Sequence[np.ndarray]
    normals: Sequence[np.ndarray | None] | None = None
    scans: Sequence[np.ndarray | None] | None = None
    base: Sequence[np.ndarray] | None = None
    base_normals: Sequence[np.ndarray] | None = None
    template: np.ndarray | None = None
    body: MeshTrack | None = None
    surface: MeshTrack | None = None

    @property
    def num_frames(self) -> int:
        return len(self.frame_names)

    @property
    def color_modes(self) -> tuple[str, ...]:
        """The modes that have something to show: "error" needs scans, "normals" needs normals."""
        has_n = self.normals is not None and any(n is not None for n in self.normals)
        has_s = self.scans is not None and any(s is not None for s in self.scans)
        return tuple(m for m, ok in zip(COLOR_MODES, (has_n, has_s, True), strict=True) if ok)

    def validate(self) -> ViewerScene:
        """Check that every per-frame layer has T frames and (N, 3) arrays; returns self."""
        T = len(self.frame_names)
        if T == 0:
            raise ShapeError(f"{self.title}: no frames to show")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ConfigError(f"{self.title}: fps {self.fps}; expected a positive rate")
        layers = {"points": self.points, "normals": self.normals, "scans": self.scans, "base": self.base,
                  "base_normals": self.base_normals,
                  "body": self.body.vertices if self.body else None,
                  "surface": self.surface.vertices if self.surface else None}
        for name, seq in layers.items():
            if seq is None:
                continue
            if len(seq) != T:
                raise ShapeError(f"{self.title}: layer {name!r} has {len(seq)} frames; expected {T}")
            for t, a in enumerate(seq):
                if a is not None and (a.ndim != 2 or a.shape[1] != 3):
                    raise ShapeError(f"{self.title}: layer {name!r} frame {t} has shape {a.shape}; "
                                     "expected (N, 3)")
        for name, seq, ref in (("normals", self.normals, self.points), ("base_normals", self.base_normals,
                                                                          self.base)):
            if seq is not None and ref is not None:
                for t, (a, b) in enumerate(zip(seq, ref, strict=True)):
                    if a is not None and a.shape != b.shape:
                        raise ShapeError(f"{self.title}: layer {name!r} frame {t} has shape {a.shape}; "
                                         f"expected {b.shape}, one normal per point")
        if self.template is not None and (self.template.ndim != 2 or self.template.shape[1] != 3):
            raise ShapeError(f"{self.title}: template has shape {self.template.shape}; expected (N, 3)")
        return self


# ----------------------------------------------------------------------------------- colours
def normal_colors(normals: np.ndarray) -> np.ndarray:
    """(N, 3) float32 RGB in [0, 1] of unit normals: n * 0.5 + 0.5 (the usual normal-map picture)."""
    return np.clip(np.asarray(normals, dtype=np.float32) * 0.5 + 0.5, 0.0, 1.0)


def frame_colors(points: np.ndarray, normals: np.ndarray | None, scan: np.ndarray | None, mode: str
                 ) -> np.ndarray:
    """(N, 3) float32 RGB in [0, 1] of one frame's points in colour ``mode``.

    "error" colours each point by its distance to the nearest scan point on the scale of
    :func:`fite.avatar.evaluate.distance_colors` (0 to 2 cm, viridis); "normals" by
    :func:`normal_colors`; a frame without the scan or normals the mode needs, and "flat", get one grey.
    """
    if mode not in COLOR_MODES:
        raise ConfigError(f"colour mode {mode!r}; expected one of {', '.join(COLOR_MODES)}")
    n = len(points)
    if mode == "error" and scan is not None and len(scan) and n:
        from fite.avatar.evaluate import distance_colors

        return distance_colors(points, scan)[0].astype(np.float32)
    if mode == "normals" and normals is not None:
        return normal_colors(normals)
    return np.broadcast_to(np.asarray(FLAT_RGB, dtype=np.float32), (n, 3)).copy()


def to_uint8(colors: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 of float RGB in [0, 1], rounded (what viser sends)."""
    return np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)


def scene_colors(scene: ViewerScene) -> dict[str, dict[str, list[np.ndarray]]]:
    """Every frame's colours, precomputed so that moving the slider only sends arrays:
    ``{layer: {mode: [(N_t, 3) uint8 per frame]}}`` for the layers "points" and (when present) "base"."""
    scans = scene.scans if scene.scans is not None else [None] * scene.num_frames
    layers = {"points": (scene.points, scene.normals)}
    if scene.base is not None:
        layers["base"] = (scene.base, scene.base_normals)
    out: dict[str, dict[str, list[np.ndarray]]] = {}
    for layer, (pts, nrm) in layers.items():
        nrm = nrm if nrm is not None else [None] * scene.num_frames
        out[layer] = {mode: [_frame_uint8(p, n, s, mode) for p, n, s in zip(pts, nrm, scans, strict=True)]
                      for mode in scene.color_modes}
    return out


def _frame_uint8(points: np.ndarray, normals: np.ndarray | None, scan: np.ndarray | None, mode: str
                 ) -> np.ndarray:
    """:func:`frame_colors` as uint8; "flat" as a read-only broadcast of one colour (no memory per point)."""
    if mode == "flat":
        return np.broadcast_to(to_uint8(np.asarray(FLAT_RGB)), (len(points), 3))
    return to_uint8(frame_colors(points, normals, scan, mode))


# ----------------------------------------------------------------------------------- camera
@dataclass(frozen=True)
class CameraPose:
    """The initial camera: where it is, what it looks at, which way is up, world frame, metres.

    Attributes:
        position: (3,) float64 camera centre. look_at: (3,) float64 target. up: (3,) float64 unit up.
        extent: the largest side of the framed box (sets point sizes and the template's offset).
        box: (2, 3) float64 min and max corners of the framed points.
    """

    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    extent: float
    box: np.ndarray


def frame_camera(points: Sequence[np.ndarray], *, fov: float = CAMERA_FOV, max_points: int = 20_000
                 ) -> CameraPose:
    """A camera in front of the body (+Z, a little to its left), Y up, far enough that the box of
    every frame's points fits the vertical field of view ``fov`` (radians). Reads at most about
    ``max_points`` points per frame."""
    sample = [np.asarray(p[:: max(1, len(p) // max_points)], dtype=np.float64) for p in points if len(p)]
    if not sample:
        raise ShapeError("camera framing: every frame is empty; expected points to frame")
    allp = np.concatenate(sample)
    lo, hi = allp.min(0), allp.max(0)
    center, size = (lo + hi) / 2, np.maximum(hi - lo, MIN_EXTENT_M)
    up = np.asarray(UP)
    span = max(float(size[1]), float(np.hypot(size[0], size[2])) / 2)  # height, or width seen at once
    dist = CAMERA_MARGIN * span / 2 / math.tan(fov / 2) + float(size[2]) / 2
    az = math.radians(CAMERA_AZIMUTH_DEG)
    direction = np.array([math.sin(az), CAMERA_LIFT, math.cos(az)])
    position = center + dist * direction / np.linalg.norm(direction)
    return CameraPose(position, center, up, float(size.max()), np.stack([lo, hi]))


def spread_indices(num: int, count: int | None) -> np.ndarray:
    """(k,) int64 indices of ``count`` frames spread evenly over ``num`` (first and last kept), as
    ``fite animate --frames`` picks them; all of them when ``count`` is None or 0."""
    if count is not None and count < 0:
        raise ConfigError(f"--frames {count}: expected a positive frame count")
    if not count or count >= num:
        return np.arange(num, dtype=np.int64)
    return np.unique(np.linspace(0, num - 1, count).round().astype(np.int64))
