"""UV posmaps of the posed body (POP's input and query grids, method §7.2).

A body's UV layout (per-face texture coordinates, seams split) is rasterised once per size into a
:class:`~fite.posmap.PosmapRaster` with one view: each pixel's body face and barycentrics. A pose's UV
posmap is then the same barycentric gather of the posed body vertices as the 4-view posmaps
(:func:`fite.posmap.gather_posmaps`); the valid pixels of the query grid are POP's points, each with
skinning weights and a local frame interpolated from the body's vertices.

Where a layout comes from (:func:`uv_layout_for`): Anny's own texture coordinates (the MakeHuman base
mesh's UV atlas) for the embedded body, a UV template OBJ with the body's faces (e.g. SMPL's), or an
automatic atlas from ``xatlas`` (optional) for a body without one.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from fite._util.checks import check_shape
from fite._util.io import load_npz, save_npz
from fite._util.tensors import dataclass_to
from fite.body import SkinnedBody, blend_transforms, forward_kinematics
from fite.errors import BodyModelError, DataError
from fite.geometry.raster import rasterize_triangles
from fite.posmap.gather import _repose_basis, gather_posmaps, lbs_basis
from fite.posmap.raster import PosmapRaster, _assemble

__all__ = ["UVLayout", "uv_layout_for", "anny_uv_layout", "load_uv_obj", "xatlas_uv_layout", "rasterize_uv",
           "UVPosmap", "uv_picture"]


@dataclass(frozen=True)
class UVLayout:
    """Texture coordinates of a body's faces.

    Attributes:
        uv: (T, 2) float64 texture coordinates in [0, 1], v pointing up (OBJ convention).
        faces: (F, 3) int64 indices into ``uv``, corner k of face f belonging to body vertex
            ``body.faces[f, k]`` (seams are where one vertex has several texture coordinates).
        source: where the layout came from (for reports).
    """

    uv: np.ndarray
    faces: np.ndarray
    source: str

    def check(self, body: SkinnedBody, *, where: str = "uv layout") -> UVLayout:
        """Shapes, range and face count against ``body``; DataError naming the field otherwise."""
        check_shape("uv", self.uv, "T 2", where=where, kind="float")
        check_shape("faces", self.faces, f"{len(body.faces)} 3", where=where, kind="int")
        if not np.isfinite(self.uv).all() or self.uv.min() < -1e-6 or self.uv.max() > 1 + 1e-6:
            raise DataError(f"{where}: field 'uv' has values in [{self.uv.min():.3g}, {self.uv.max():.3g}]; "
                            "expected texture coordinates in [0, 1]")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.uv)):
            raise DataError(f"{where}: field 'faces' indexes outside the {len(self.uv)} texture coordinates")
        return self


def _anny_topology(body: SkinnedBody) -> str | None:
    try:
        src = json.loads(body.source) if body.source else {}
    except (TypeError, ValueError):
        return None
    return src.get("topology") if isinstance(src, dict) and src.get("model") == "anny" else None


def anny_uv_layout(body: SkinnedBody) -> UVLayout:
    """Anny's texture coordinates for a body built by :func:`fite.body.build_anny` (any phenotype: the
    topology, and so the layout, is shared); cached beside anny's model data."""
    from fite.body.anny_rig import TOPOLOGIES, anny_cache_dir, anny_version, make_anny_model

    topology = _anny_topology(body)
    key = next((k for k, v in TOPOLOGIES.items() if v == topology), None)
    if key is None:
        raise BodyModelError(f"body from {body.source[:60]!r}: not an anny body; give a UV template OBJ")
    cache = anny_cache_dir() / f"uv_{key}_{anny_version()}.npz"
    if cache.is_file():
        z = load_npz(cache)
        faces_ok = z["body_faces"].shape == tuple(body.faces.shape) and \
            np.array_equal(z["body_faces"], body.faces.cpu().numpy())
        if faces_ok:
            return UVLayout(z["uv"], z["faces"], f"anny {topology}").check(body)
    model = make_anny_model(key)
    faces = torch.as_tensor(model.faces, dtype=torch.int64).cpu().numpy()
    if faces.shape != tuple(body.faces.shape) or not np.array_equal(faces, body.faces.cpu().numpy()):
        raise BodyModelError(f"anny {topology}: the body's faces differ from anny's; rebuild the body")
    uv = model.texture_coordinates.detach().cpu().double().numpy()
    uv_faces = torch.as_tensor(model.face_texture_coordinate_indices).cpu().numpy().astype(np.int64)
    os.makedirs(cache.parent, exist_ok=True)
    save_npz(cache, {"uv": uv, "faces": uv_faces, "body_faces": faces})
    return UVLayout(uv, uv_faces, f"anny {topology}").check(body)


def _match_corners(obj_v: np.ndarray, obj_t: np.ndarray, body_faces: np.ndarray, where: str) -> np.ndarray:
    """Texture index of each body face corner from OBJ faces (vertex and texture indices), any face order."""
    V = int(max(body_faces.max(), obj_v.max())) + 1

    def keys(f: np.ndarray) -> np.ndarray:
        s = np.sort(f, axis=1).astype(np.int64)
        return (s[:, 0] * V + s[:, 1]) * V + s[:, 2]

    k_obj, k_body = keys(obj_v), keys(body_faces)
    order = np.argsort(k_obj)
    pos = np.searchsorted(k_obj[order], k_body)
    pos = np.minimum(pos, len(order) - 1)
    found = k_obj[order][pos] == k_body
    if not found.all():
        raise DataError(f"{where}: {int((~found).sum())} of the body's {len(body_faces)} faces are not in "
                        "the OBJ; a UV template must have the body's faces")
    src = order[pos]  # OBJ face of each body face
    same = obj_v[src][:, None, :] == body_faces[:, :, None]  # (F, body corner, OBJ corner)
    return np.take_along_axis(obj_t[src], same.argmax(axis=2), axis=1)


def load_uv_obj(path: str | os.PathLike, body: SkinnedBody) -> UVLayout:
    """A UV template OBJ (``v``, ``vt`` and ``f v/vt`` lines; triangles) on the body's vertices."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: file not found (a UV template OBJ)")
    vt, fv, ft = [], [], []
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "vt":
            vt.append([float(parts[1]), float(parts[2])])
        elif parts[0] == "f":
            corners = [c.split("/") for c in parts[1:]]
            if len(corners) != 3 or any(len(c) < 2 or not c[1] for c in corners):
                raise DataError(f"{path}: face line {line!r}; expected a triangle 'f v/vt v/vt v/vt'")
            fv.append([int(c[0]) - 1 for c in corners])
            ft.append([int(c[1]) - 1 for c in corners])
    if not vt or not fv:
        raise DataError(f"{path}: no 'vt' or 'f' lines; expected a UV template OBJ")
    faces = _match_corners(np.asarray(fv), np.asarray(ft), body.faces.cpu().numpy(), str(path))
    return UVLayout(np.asarray(vt, dtype=np.float64), faces.astype(np.int64), str(path)).check(body, where=str(path))


def xatlas_uv_layout(body: SkinnedBody) -> UVLayout:
    """An automatic UV atlas of the rest body (``xatlas``, optional: ``pip install xatlas``)."""
    from fite._util.deps import require

    xatlas = require("xatlas", feature="a UV layout for a body without one")
    v = body.vertices.cpu().numpy().astype(np.float32)
    f = body.faces.cpu().numpy().astype(np.uint32)
    vmap, indices, uvs = xatlas.parametrize(v, f)
    corners = np.asarray(vmap)[np.asarray(indices)]
    faces = _match_corners(corners, np.asarray(indices), f.astype(np.int64), "xatlas")
    return UVLayout(np.asarray(uvs, dtype=np.float64), faces.astype(np.int64), "xatlas").check(body)


def uv_layout_for(body: SkinnedBody, uv_template: str | os.PathLike | None = None) -> UVLayout:
    """The body's UV layout: ``uv_template`` if given, Anny's for an anny body, else xatlas's."""
    if uv_template is not None:
        return load_uv_obj(uv_template, body)
    if _anny_topology(body) is not None:
        return anny_uv_layout(body)
    return xatlas_uv_layout(body)


def rasterize_uv(layout: UVLayout, body_faces: np.ndarray, size: int) -> PosmapRaster:
    """One-view raster of the layout: pixel (row, col) is sampled at u = (col + ½)/size,
    v = 1 − (row + ½)/size; its barycentrics weigh the corners of ``body_faces`` (the body's vertices)."""
    uvz = np.zeros((len(layout.uv), 3))
    uvz[:, 0] = layout.uv[:, 0] * size
    uvz[:, 1] = (1.0 - layout.uv[:, 1]) * size
    frags = rasterize_triangles(uvz, layout.faces, size)
    return _assemble(frags.pix_to_face[None], frags.bary[None], np.ascontiguousarray(body_faces, dtype=np.int64))


def _pixel_grid(pixels: np.ndarray, size: int) -> np.ndarray:
    """(N,) flat pixel indices → (N, 2) grid_sample coordinates (x column, y row; align_corners=False)."""
    row, col = np.divmod(pixels, size)
    return np.stack([(2 * col + 1) / size - 1, (2 * row + 1) / size - 1], axis=1)


@dataclass(frozen=True)
class UVPosmap:
    """What is fixed per body for POP: the UV rasters and the query pixels' weights.

    Attributes:
        layout: the UV layout.
        input_raster: one-view raster at the input size (POP: 128²).
        query_raster: one-view raster at the query size (POP: 256²); its valid pixels are the points.
        basis: (V, 4J) float32 LBS basis of the rest body (:func:`fite.posmap.gather.lbs_basis`).
        query_grid: (N, 2) float32 grid_sample coordinates of the valid query pixels, row-major order.
        query_faces: (N, 3) int64 body vertices of each query pixel's face.
        query_bary: (N, 3) float32 their barycentric weights.
        query_weights: (N, J) float32 skinning weights interpolated at the query pixels.
        body: the body.
    """

    layout: UVLayout
    input_raster: PosmapRaster
    query_raster: PosmapRaster
    basis: Tensor
    query_grid: Tensor
    query_faces: Tensor
    query_bary: Tensor
    query_weights: Tensor
    body: SkinnedBody

    @classmethod
    def build(cls, body: SkinnedBody, layout: UVLayout, *, input_size: int = 128,
              query_size: int = 256) -> UVPosmap:
        """Rasterise the layout at both sizes and interpolate the weights at the valid query pixels."""
        layout = layout.check(body)
        faces = body.faces.cpu().numpy()
        inp, qry = rasterize_uv(layout, faces, input_size), rasterize_uv(layout, faces, query_size)
        pixels = np.flatnonzero(qry.mask[0].numpy())
        if len(pixels) == 0:
            raise DataError(f"uv layout {layout.source}: no pixel of the {query_size}² query grid is covered")
        f = faces[qry.pix_to_face[0].numpy().reshape(-1)[pixels]]  # (N, 3)
        bary = qry.bary[0].reshape(-1, 3)[torch.from_numpy(pixels)].float()  # (N, 3)
        w = body.weights.float().cpu()
        weights = (w[torch.from_numpy(f)] * bary[..., None]).sum(1)  # (N, J)
        rest = body.vertices.float().cpu()
        return cls(layout, inp, qry, lbs_basis(rest, w), torch.from_numpy(_pixel_grid(pixels, query_size)).float(),
                   torch.from_numpy(f), bary, weights, body)

    @property
    def num_points(self) -> int:
        """N, the valid query pixels."""
        return int(self.query_grid.shape[0])

    @property
    def input_size(self) -> int:
        return self.input_raster.size[0]

    @property
    def query_size(self) -> int:
        return self.query_raster.size[0]

    def to(self, device=None, dtype=None) -> UVPosmap:
        moved = dataclass_to(self, device, dtype)
        return dataclasses.replace(moved, input_raster=self.input_raster.to(device),
                                   query_raster=self.query_raster.to(device), body=self.body.to(device))

    def posed_vertices(self, pose: Tensor, *, remove_root: bool = False) -> Tensor:
        """(B, J, 3) poses → (B, V, 3) LBS-posed body vertices, float32, no translation."""
        check_shape("pose", pose, f"B {self.body.num_joints} 3", where="UVPosmap", kind="float")
        return _repose_basis(self.basis, self.body, pose.float(), remove_root)

    def input_posmaps(self, pose: Tensor) -> Tensor:
        """(B, J, 3) poses → (B, 1, 3, h, w) input UV posmaps, root orientation removed (as the 4 views)."""
        return gather_posmaps(self.input_raster, self.posed_vertices(pose, remove_root=True))

    def query_points(self, posed_vertices: Tensor) -> Tensor:
        """(B, V, 3) posed vertices → (B, N, 3) their barycentric interpolation at the query pixels."""
        corners = posed_vertices[:, self.query_faces]  # (B, N, 3, 3)
        return (corners * self.query_bary[None, :, :, None]).sum(2)

    def query_normals(self, posed_vertices: Tensor) -> Tensor:
        """(B, V, 3) posed vertices → (B, N, 3) unit normals: area-weighted vertex normals, interpolated."""
        f = self.body.faces.to(posed_vertices.device)
        a, b, c = (posed_vertices[:, f[:, k]] for k in range(3))
        fn = torch.linalg.cross(b - a, c - a)  # (B, F, 3), length = 2 × area
        vn = torch.zeros_like(posed_vertices)
        for k in range(3):
            vn.index_add_(1, f[:, k], fn)
        return F.normalize(self.query_points(F.normalize(vn, dim=-1)), dim=-1)

    def query_frames(self, pose: Tensor) -> Tensor:
        """(B, J, 3) full poses → (B, N, 3, 3) local frames Σ_j w̄_j R_j: the bone rotations blended with the
        interpolated weights, i.e. the per-vertex LBS frames interpolated like the positions."""
        A = forward_kinematics(pose.float(), self.body.joints.float(), self.body.parents).A  # (B, J, 4, 4)
        return blend_transforms(self.query_weights, A)[..., :3, :3]


def uv_picture(uvp: UVPosmap, *, size: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8 picture of the query grid: the rest body's position as colour at valid pixels,
    white elsewhere (the layout and its seams at a glance)."""
    v = uvp.body.vertices.float()[None]
    x = uvp.query_points(v)[0].numpy()
    lo, hi = x.min(0), x.max(0)
    rgb = (x - lo) / np.maximum(hi - lo, 1e-9)
    S = uvp.query_size
    img = np.full((S * S, 3), 255, dtype=np.uint8)
    pixels = np.flatnonzero(uvp.query_raster.mask[0].numpy())
    img[pixels] = np.rint(40 + 200 * rgb).astype(np.uint8)
    img = img.reshape(S, S, 3)
    if size is not None and size != S:
        idx = np.arange(size) * S // size
        img = img[idx][:, idx]
    return img
