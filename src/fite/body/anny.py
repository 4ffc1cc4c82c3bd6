"""The embedded default body: an Anny adult as a SkinnedBody, plus the MakeHuman-topology body on the same
skeleton for garment binding (method §1.2 for the T-pose the canonical pose needs).

``build_anny`` asks the ``anny`` package (Apache-2.0 code, CC0 data) for one phenotype on two topologies:
``anny-noeyes-notongue`` (a single watertight surface, the body fite trains on) and the full MakeHuman
vertex set (19158 vertices, helper layers included) that MakeHuman garments bind to. Both use anny's
``cmu_mb`` rig reduced to SMPL's 24 joints (see ``anny_rig``), anny's rest pose (an A-pose) as pose 0, and a
T-pose derived by aligning bone directions. Results are cached in :func:`anny_cache_dir` keyed by phenotype:
a cold build takes about a minute, a cached one well under a second.

Default subject: a young adult woman (gender 1.0, age 2/3 = anny's "young" anchor), every other phenotype
0.5 (race weights equal).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from fite._util.io import load_npz, save_npz
from fite._util.tensors import dataclass_to
from fite.body.anny_rig import (
    ANNY_RIG,
    BONES_TO_REMOVE,
    PHENOTYPE_NAMES,
    TOPOLOGIES,
    anny_cache_dir,
    anny_forward_vertices,
    anny_version,
    body_from_model,
    check_phenotype,
    make_anny_model,
)
from fite.body.skinned_body import SkinnedBody
from fite.errors import BodyModelError, FiteError

log = logging.getLogger(__name__)

__all__ = ["AnnyBuild", "anny_cache_dir", "build_anny", "default_body", "anny_forward_vertices",
           "DEFAULT_PHENOTYPE", "PHENOTYPE_NAMES"]

BUILD_FORMAT = 1  # bump when the extraction changes, so stale cached builds are rebuilt
DEFAULT_PHENOTYPE = check_phenotype({"gender": 1.0, "age": 2 / 3})
MAKEHUMAN_VERTEX_COUNT = 19158  # hm08 with its helper layers
_INDEX_FILE = "anny_build.npz"


@dataclass(frozen=True)
class AnnyBuild:
    """One Anny phenotype on two topologies sharing one skeleton.

    Attributes:
        body: the ``anny-noeyes-notongue`` body (watertight, one component): the embedded default.
        makehuman: the MakeHuman-topology body (19158 vertices incl. helper layers), same joints,
            parents, names and T-pose as ``body``.
        body_to_makehuman: (V_body,) int64 makehuman vertex index of each body vertex (equal rest positions).
        phenotype: the 11 anny phenotype values the bodies were built from.
    """

    body: SkinnedBody
    makehuman: SkinnedBody
    body_to_makehuman: Tensor
    phenotype: dict[str, float]

    def to(self, device=None, dtype=None) -> AnnyBuild:
        changes = {"body": self.body.to(device, dtype), "makehuman": self.makehuman.to(device, dtype)}
        moved = dataclass_to(self, device)  # body_to_makehuman stays int64
        return dataclasses.replace(moved, **changes)

    def save(self, folder: str | os.PathLike, *, body_file: str = "body.npz") -> None:
        """Write ``body.npz`` (or ``body_file``), ``makehuman.npz`` (SkinnedBody files) and ``anny_build.npz``
        (index map, phenotype and both hashes) into ``folder``, each atomically."""
        folder = Path(folder)
        self.body.save(folder / body_file)
        self.makehuman.save(folder / "makehuman.npz")
        save_npz(folder / _INDEX_FILE, {
            "body_to_makehuman": self.body_to_makehuman.detach().cpu().numpy().astype(np.int64),
            "phenotype": np.array(json.dumps(self.phenotype, sort_keys=True), dtype=np.str_),
            "body_hash": np.array(self.body.hash, dtype=np.str_),
            "makehuman_hash": np.array(self.makehuman.hash, dtype=np.str_),
        })

    @classmethod
    def load(cls, folder: str | os.PathLike, *, body_file: str = "body.npz") -> AnnyBuild:
        """Read a folder written by :meth:`save`; a missing, altered or inconsistent file is a BodyModelError."""
        folder = Path(folder)
        body = SkinnedBody.load(folder / body_file)
        makehuman = SkinnedBody.load(folder / "makehuman.npz")
        path = folder / _INDEX_FILE
        try:
            z = load_npz(path)
            index = torch.from_numpy(np.asarray(z["body_to_makehuman"]).astype(np.int64))
            phenotype = {k: float(v) for k, v in json.loads(str(z["phenotype"])).items()}
            hashes = (str(z["body_hash"]), str(z["makehuman_hash"]))
        except (KeyError, ValueError, TypeError) as e:
            raise BodyModelError(f"{path}: fields body_to_makehuman, phenotype, body_hash, makehuman_hash "
                                 f"cannot be read ({e})") from e
        except FiteError as e:
            raise BodyModelError(str(e)) from e
        if hashes != (body.hash, makehuman.hash):
            raise BodyModelError(f"{path}: hashes {hashes} do not match body.npz/makehuman.npz "
                                 f"({body.hash}, {makehuman.hash})")
        build = cls(body=body, makehuman=makehuman, body_to_makehuman=index, phenotype=phenotype)
        build.check(where=str(folder))
        return build

    def check(self, *, where: str = "anny build") -> AnnyBuild:
        """Check the index map and the shared skeleton; return self."""
        V, Vm = self.body.num_vertices, self.makehuman.num_vertices
        idx = self.body_to_makehuman
        if tuple(idx.shape) != (V,) or idx.dtype != torch.int64:
            raise BodyModelError(f"{where}: field 'body_to_makehuman' has shape {tuple(idx.shape)} "
                                 f"dtype {idx.dtype}; expected ({V},) int64")
        if V and (int(idx.min()) < 0 or int(idx.max()) >= Vm):
            raise BodyModelError(f"{where}: field 'body_to_makehuman' indexes outside [0, {Vm})")
        same = (self.body.joint_names == self.makehuman.joint_names
                and torch.equal(self.body.parents, self.makehuman.parents)
                and torch.allclose(self.body.joints, self.makehuman.joints, atol=1e-9)
                and torch.allclose(self.body.tpose, self.makehuman.tpose, atol=1e-9))
        if not same:
            raise BodyModelError(f"{where}: body and makehuman skeletons differ; expected the same joints")
        return self


def _build_key(phenotype: dict[str, float]) -> str:
    spec = {"format": BUILD_FORMAT, "anny": anny_version(), "rig": ANNY_RIG, "removed": sorted(BONES_TO_REMOVE),
            "topologies": TOPOLOGIES, "phenotype": {k: round(v, 12) for k, v in phenotype.items()}}
    return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:20]


@contextlib.contextmanager
def _anny_logs_at_debug():
    """anny logs each cache read and write at INFO; show them only when fite's own log is at DEBUG."""
    anny_log = logging.getLogger("anny")
    old = anny_log.level
    if not log.isEnabledFor(logging.DEBUG):
        anny_log.setLevel(logging.WARNING)
    try:
        yield
    finally:
        anny_log.setLevel(old)


def _extract(phenotype: dict[str, float], progress: bool) -> AnnyBuild:
    from tqdm import tqdm

    bodies, indices = {}, {}
    with _anny_logs_at_debug(), tqdm(total=len(TOPOLOGIES), desc="anny body", disable=not progress) as bar:
        for name in TOPOLOGIES:
            bar.set_postfix_str(name)
            model = make_anny_model.__wrapped__(name)  # uncached: free each model before the next one
            bodies[name], indices[name] = body_from_model(model, phenotype, name)
            del model
            gc.collect()
            bar.update()
    body, makehuman = bodies["body"], bodies["makehuman"]
    if makehuman.num_vertices != MAKEHUMAN_VERTEX_COUNT or not torch.equal(indices["makehuman"],
                                                                          torch.arange(MAKEHUMAN_VERTEX_COUNT)):
        raise BodyModelError(f"anny {anny_version()}: the makehuman topology has {makehuman.num_vertices} "
                             f"vertices in non-base order; expected hm08's {MAKEHUMAN_VERTEX_COUNT}")
    # The makehuman body is in hm08 order, so a body vertex's hm08 index is its makehuman index.
    index = indices["body"]
    err = float((makehuman.vertices[index] - body.vertices).abs().max())
    if err > 1e-9:
        raise BodyModelError(f"anny {anny_version()}: body and makehuman rest vertices differ by {err:.3g} m "
                             "under the base-mesh index map; expected equal")
    return AnnyBuild(body=body, makehuman=makehuman, body_to_makehuman=index, phenotype=phenotype).check()


def build_anny(
    *,
    gender: float = 1.0,
    age: float = 2 / 3,
    muscle: float = 0.5,
    weight: float = 0.5,
    height: float = 0.5,
    proportions: float = 0.5,
    cupsize: float = 0.5,
    firmness: float = 0.5,
    african: float = 0.5,
    asian: float = 0.5,
    caucasian: float = 0.5,
    progress: bool = False,
    use_cache: bool = True,
) -> AnnyBuild:
    """Build (or load from the cache) the Anny body of one phenotype on both topologies.

    Phenotypes are in anny's units: gender 0 = male, 1 = female; age −1/3 newborn, 0 baby, 1/3 child,
    2/3 young adult, 1 old; the others in [0, 1] (0.5 average); african/asian/caucasian are relative
    weights, normalised by their sum.

    Args:
        gender, age, muscle, weight, height, proportions, cupsize, firmness, african, asian, caucasian:
            phenotype values (defaults: a young adult woman of average build).
        progress: show a progress bar over the two topologies.
        use_cache: read and write the built bodies under ``anny_cache_dir()/fite``.

    Returns:
        AnnyBuild with float64 bodies in the canonical frame (Y up, +Z front, +X left, metres).

    Raises:
        BodyModelError: a phenotype value out of range, or anny data that do not map onto SMPL's skeleton.
        MissingDependencyError: anny is not installed.
    """
    phenotype = check_phenotype({
        "gender": gender, "age": age, "muscle": muscle, "weight": weight, "height": height,
        "proportions": proportions, "cupsize": cupsize, "firmness": firmness, "african": african,
        "asian": asian, "caucasian": caucasian,
    })
    folder = anny_cache_dir() / "fite" / f"build_{_build_key(phenotype)}"
    if use_cache and folder.is_dir():
        try:
            build = AnnyBuild.load(folder)
            log.debug("loaded cached anny build from %s", folder)
            return build
        except FiteError as e:
            log.warning("cached anny build %s is unusable (%s); rebuilding", folder, e)
            shutil.rmtree(folder, ignore_errors=True)
    t0 = time.perf_counter()
    build = _extract(phenotype, progress)
    log.info("built anny body (%d + %d vertices) in %.1f s", build.body.num_vertices,
             build.makehuman.num_vertices, time.perf_counter() - t0)
    if use_cache:
        build.save(folder)
    return build


def default_body() -> SkinnedBody:
    """The embedded default body: ``build_anny()``'s anny-noeyes-notongue body."""
    return build_anny().body
