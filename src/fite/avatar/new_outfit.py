"""A new outfit's subject folder made from one scan, so ``fite fit`` needs only a trained run and the scan.

Stage 2's fitting (method §7.2) needs the outfit's body, its template (stage 1) and, to build that
template, a skinning field of the body (stage 0). :func:`prepare_outfit` makes whatever of these a
subject folder lacks: ``body.npz`` (a given one, that of the subject folder the scan lies in, else the
body every trained subject of the run shares), ``fite/skinning.npz`` (a trained subject's field copied
byte for byte when it was solved for the same body, compared by the body's content hash; otherwise
solved anew with the run's skinning preset) and ``fite/template.npz`` (stage 1 on the folder's training
scans: in a folder fite builds, exactly the one scan). Without a folder the outfit's folder is
``RUN/fits/<name>``, the same folder ``fite fit`` keeps its fitted features in.
"""

from __future__ import annotations

import dataclasses
import filecmp
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from fite._util.io import atomic_copy, load_npz
from fite._util.stage_args import PRESET_NAMES
from fite.data import Subject
from fite.data.frame import (
    POSE_FIELDS,
    SCAN_MESH_FIELDS,
    SCAN_POINT_FIELDS,
    ScanFrame,
    frame_from_arrays,
)
from fite.data.layout import SPLITS
from fite.errors import ConfigError, DataError

if TYPE_CHECKING:
    from fite.avatar.config import AvatarConfig
    from fite.avatar.run import RunFolder
    from fite.skinning.config import SkinningConfig
    from fite.template.config import TemplateConfig

log = logging.getLogger(__name__)

__all__ = ["PreparedOutfit", "prepare_outfit", "scan_source", "shared_field", "run_body_path",
           "default_preset", "outfit_name"]

DEFAULT_PRESET = "demo"
"""Stage 0/1 preset of a new outfit when the run records none of the shared vocabulary."""


@dataclass(frozen=True)
class PreparedOutfit:
    """What :func:`prepare_outfit` found and made.

    Attributes:
        subject: the outfit's subject folder.
        scan: the scan to fit (the copy in ``subject/train/`` when fite built the folder).
        frame: the scan, read and checked.
        source: the folder whose test frames measure the fit (the given subject folder, or the
            subject folder the scan was read from), or None.
        body: where ``body.npz`` came from ("kept" when the folder had it).
        skinning: "kept", "shared from <path>", "solved (<preset>, <R>³)" or "not needed".
        template: "kept", "built (<preset>, <steps> steps)" or "not needed".
        seconds: wall time of each step that ran, by step name.
    """

    subject: Path
    scan: Path
    frame: ScanFrame
    source: Path | None
    body: str
    skinning: str
    template: str
    seconds: dict[str, float]

    def record(self) -> dict:
        """What ``fit.json`` keeps of the preparation (plain JSON)."""
        return {"body": self.body, "skinning": self.skinning, "template": self.template,
                "source": str(self.source) if self.source is not None else None,
                "seconds": {k: round(v, 1) for k, v in self.seconds.items()}}


# ----------------------------------------------------------------------------------- where things are
def scan_source(scan: str | Path) -> Path | None:
    """The subject folder a scan lies in (``<subject>/<split>/<frame>.npz`` beside a ``body.npz``), or None."""
    split = Path(scan).resolve().parent
    root = split.parent
    return root if split.name in SPLITS and (root / "body.npz").is_file() else None


def outfit_name(scan: str | Path) -> str:
    """The default name of a new outfit: its scan's subject folder's, else the scan file's stem."""
    source = scan_source(scan)
    return source.name if source is not None else Path(scan).stem


def default_preset(extra: dict) -> str:
    """The stage 0/1 preset of a run's new outfits: the run's preset when it is one of the shared
    vocabulary (``tiny``, ``demo``, ...), else ``demo``."""
    preset = extra.get("preset")
    return preset if preset in PRESET_NAMES else DEFAULT_PRESET


def run_body_path(subjects: Sequence[Subject]) -> Path:
    """``body.npz`` of the run's trained subjects, which must all share one body.

    Raises:
        DataError: no trained subject has a body, or their bodies differ (then the scan's body must be given).
    """
    with_body = [s for s in subjects if s.body_path.is_file()]
    if not with_body:
        raise DataError(f"{', '.join(str(s.root) for s in subjects)}: no body.npz in the run's subjects; "
                        "give the scan's body (--body)")
    hashes = {s.body.hash for s in with_body}
    if len(hashes) > 1:
        raise DataError(f"the run's subjects have {len(hashes)} bodies ({', '.join(sorted(hashes))}); "
                        "give the scan's body (--body)")
    return with_body[0].body_path


def shared_field(body_hash: str, subjects: Sequence[Subject]) -> Path | None:
    """The first trained subject's ``fite/skinning.npz`` solved for the body of ``body_hash`` (its
    recorded body hash), or None when no trained subject has one for this body."""
    from fite.skinning import read_field_header

    for s in subjects:
        if s.skinning_path.is_file() and read_field_header(s.skinning_path)["body_hash"] == body_hash:
            return s.skinning_path
    return None


def _recorded_hash(path: Path) -> str | None:
    """The ``body_hash`` a stage output records, or None when the file is absent."""
    if not path.is_file():
        return None
    z = load_npz(path, keys=("body_hash",))
    if "body_hash" not in z:
        raise DataError(f"{path}: missing field 'body_hash'; not a fite stage output")
    return str(z["body_hash"])


def _read_scan(path: Path, needs: tuple[str, ...], why: str, num_joints: int) -> ScanFrame:
    """The scan at ``path``, with the fields ``needs`` and a pose of the body's joint count.

    Raises:
        DataError: an unreadable file or a missing field (naming the file, the field and what needs it).
        ShapeError, NonFiniteError: see :func:`fite.data.frame.frame_from_arrays`.
    """
    z = load_npz(path)
    missing = [k for k in needs if k not in z]
    if missing:
        raise DataError(f"{path}: missing field(s) {', '.join(missing)}; a new outfit's scan needs "
                        f"{', '.join(needs)} ({why})")
    return frame_from_arrays(z, name=path.stem, where=str(path), num_joints=num_joints)


# ----------------------------------------------------------------------------------- the steps
def _body(folder: Path, body_path: Path | None, scan: Path, trained: Sequence[Subject]) -> tuple[str, Path]:
    """(where the body comes from, its body.npz) of the outfit; "kept" when the folder has one."""
    from fite.body import SkinnedBody

    own = folder / "body.npz"
    if own.is_file():
        if body_path is not None and SkinnedBody.load(body_path).hash != SkinnedBody.load(own).hash:
            raise DataError(f"--body {body_path}: another body than {own}; give one or the other")
        return "kept", own
    if body_path is not None:
        return str(body_path), Path(body_path)
    source = scan_source(scan)
    path = source / "body.npz" if source is not None else run_body_path(trained)
    return str(path), path


def _skinning(subject: Subject, trained: Sequence[Subject], cfg: SkinningConfig, preset: str, *, seed: int, progress: bool,
              echo: Callable[[str], None], device: torch.device | str = "cpu") -> str:
    """Give ``subject`` a skinning field of its body: kept, shared from a trained subject, or solved."""
    from fite.skinning.build import run_skinning
    from fite.skinning.io import copy_field

    body_hash = subject.body.hash
    if _recorded_hash(subject.skinning_path) == body_hash:
        return "kept"
    src = shared_field(body_hash, trained)
    if src is not None:
        copy_field(src, subject.artefact_dir)
        echo(f"fite fit: skinning field shared from {src} (same body {body_hash})")
        return f"shared from {src}"
    theirs = sorted({s.body.hash for s in trained if s.body_path.is_file()})
    echo(f"fite fit: body {body_hash} differs from the run's subjects' ({', '.join(theirs)}): solving a new "
         f"skinning field (preset {preset}, {cfg.resolution}³)")
    run_skinning(subject, cfg, seed=seed, fresh=True, progress=progress, device=torch.device(device))
    return f"solved ({preset}, {cfg.resolution}³)"


def _template(subject: Subject, cfg: TemplateConfig, preset: str, *, seed: int, progress: bool,
              echo: Callable[[str], None], device: torch.device | str = "cpu") -> str:
    """Build ``subject``'s stage-1 template from its training scans (in a built folder, the one scan)."""
    from fite.template.build import run_template

    n = len(subject.frame_paths("train"))
    echo(f"fite fit: template of {subject.name} from {n} scan(s) (stage 1, preset {preset}, {cfg.steps} steps)")
    run_template(subject, cfg, preset=preset, seed=seed, fresh=True, progress=progress, device=device)
    return f"built ({preset}, {cfg.steps} steps)"


def _resolve_folder(run: RunFolder, scan: Path, subject: str | Path | None, name: str | None,
                    trained: Sequence[Subject]) -> tuple[Path, bool]:
    """(the outfit's folder, whether fite builds it) from ``subject`` or ``name``, refused when the
    name is a trained subject's."""
    if subject is not None:
        if name is not None:
            raise ConfigError(f"--name {name}: names the folder fite builds; with --subject the folder's "
                              "own name is used")
        folder = Path(subject)
        if not folder.is_dir():
            raise DataError(f"{folder}: subject folder not found")
        return folder, False
    name = name if name is not None else outfit_name(scan)
    if not name or Path(name).name != name or name.startswith("."):
        raise ConfigError(f"--name {name!r}: expected a plain folder name")
    return run.fit_dir(name), True


def _stage_settings(cfg: AvatarConfig, extra: dict, template_cfg: TemplateConfig | None,
                    template_preset: str | None, skinning_cfg: SkinningConfig | None,
                    skinning_preset: str | None) -> tuple[TemplateConfig, str, SkinningConfig, str]:
    """(stage-1 config, its preset, stage-0 config, its preset) of a new outfit; the field's leg angle
    is the run's, so the template sits in the run's canonical pose.

    Raises:
        ConfigError: a template with fewer points than the run's ``num_points``.
    """
    from fite.skinning import config as skinning_config
    from fite.template import config as template_config

    preset_t = template_preset or default_preset(extra)
    preset_s = skinning_preset or default_preset(extra)
    tcfg = template_cfg or template_config.preset(preset_t)
    if tcfg.num_points < cfg.num_points:
        raise ConfigError(f"template preset {preset_t}: {tcfg.num_points} points, but the run needs "
                          f"num_points={cfg.num_points}; raise the template's num_points")
    scfg = dataclasses.replace(skinning_cfg or skinning_config.preset(preset_s), leg_angle_deg=cfg.leg_angle_deg)
    return tcfg, preset_t, scfg, preset_s


def _place_scan(folder: Path, build: bool, scan: Path, body_from: str, body_file: Path) -> tuple[Path, Path | None]:
    """Write the body (unless kept) and, into a built folder's ``train/``, the scan; returns (the scan
    to fit, the folder whose test frames measure the fit or None).

    Raises:
        DataError: the built folder holds another scan under the scan's name.
    """
    origin = scan_source(scan) if build else folder
    if build and origin is not None and origin.resolve() == folder.resolve():
        origin = None  # the scan is the built folder's own: that folder has no test frames
    dst = folder / "train" / f"{scan.stem}.npz" if build else scan
    if build and dst.is_file() and not dst.samefile(scan) and not filecmp.cmp(dst, scan, shallow=False):
        raise DataError(f"{dst}: another scan than {scan} under its name; give the new outfit another "
                        f"--name or delete {folder}")
    if body_from != "kept":
        atomic_copy(body_file, folder / "body.npz")
    if not dst.is_file():
        atomic_copy(scan, dst)
    return dst, origin


def prepare_outfit(run: RunFolder, scan: str | Path, *, cfg: AvatarConfig, extra: dict,
                   subject: str | Path | None = None, name: str | None = None, body: str | Path | None = None,
                   template_cfg: TemplateConfig | None = None, template_preset: str | None = None,
                   skinning_cfg: SkinningConfig | None = None, skinning_preset: str | None = None,
                   stand_in: bool = False, seed: int = 0, progress: bool = True,
                   echo: Callable[[str], None] = log.info, device: torch.device | str = "cpu") -> PreparedOutfit:
    """Give a new outfit of ``run`` the subject folder its fitting needs, building only what is missing.

    Args:
        run: the trained run.
        scan: the outfit's one scan, a frame npz (pose, transl, scan_pc, scan_n; and scan_v, scan_f
            when its one-scan template is built).
        cfg: the run's AvatarConfig; extra: its recorded facts (``subjects``, ``preset``).
        subject: an existing subject folder of the outfit; None builds ``RUN/fits/<name>`` with the
            body, the scan in ``train/``, the skinning field and the template.
        name: the built folder's name (default :func:`outfit_name` of the scan).
        body: the scan's ``body.npz`` (default: the folder's, the scan's subject folder's, else the run's).
        template_cfg: stage-1 settings (default the ``template_preset`` preset).
        template_preset: stage-1 preset name (default :func:`default_preset`).
        skinning_cfg: stage-0 settings used when the body is not the run's (default the
            ``skinning_preset`` preset); its leg angle is set to the run's.
        skinning_preset: stage-0 preset name (default :func:`default_preset`).
        stand_in: the fit uses the minimal body as template, so neither template nor field is made.
        seed: seed of stage 0's surface samples and stage 1's training.
        progress: tqdm bars of stages 0 and 1.
        echo: where the progress lines go (the command prints them).
        device: where a new skinning field is solved and a new template trained.

    Returns:
        PreparedOutfit: the folder, the checked scan, where its test frames are and what was done.

    Raises:
        DataError: a bad scan file, a missing folder, a name of a trained subject, a folder holding
            another scan under the scan's name, or bodies that cannot be told apart.
        ConfigError: a template preset with fewer points than the run needs.
    """
    from fite.avatar.methods import uses_template
    from fite.body import SkinnedBody

    scan = Path(scan)
    trained = [Subject(p) for p in extra["subjects"]]
    folder, build = _resolve_folder(run, scan, subject, name, trained)
    if folder.resolve() in {s.root.resolve() for s in trained} or (build and folder.name in
                                                                 {s.name for s in trained}):
        raise DataError(f"{folder.name}: already a trained subject of {run.root}; give the new outfit another --name")
    needs_template = uses_template(cfg) and not stand_in
    if needs_template:
        tcfg, preset_t, scfg, preset_s = _stage_settings(cfg, extra, template_cfg, template_preset, skinning_cfg,
                                                         skinning_preset)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    body_from, body_file = _body(folder, Path(body) if body is not None else None, scan, trained)
    the_body = SkinnedBody.load(body_file)
    build_template = needs_template and _recorded_hash(folder / "fite" / "template.npz") != the_body.hash
    fields, why = POSE_FIELDS + SCAN_POINT_FIELDS, "fitting reads the points and normals"
    if build_template and build:
        fields, why = fields + SCAN_MESH_FIELDS, why + "; its one-scan template, the closed mesh"
    frame = _read_scan(scan, fields, why, the_body.num_joints)  # before anything is written
    scan, origin = _place_scan(folder, build, scan, body_from, body_file)
    seconds["body_and_scan"] = time.perf_counter() - t0
    if body_from != "kept":
        echo(f"fite fit: body of {folder.name} from {body_from}")
    out = Subject(folder)
    tpl = "kept" if needs_template else "not needed"
    skin = "kept" if _recorded_hash(out.skinning_path) == the_body.hash else "not needed"
    if build_template:
        t0 = time.perf_counter()
        skin = _skinning(out, trained, scfg, preset_s, seed=seed, progress=progress, echo=echo, device=device)
        seconds["skinning"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        tpl = _template(out, tcfg, preset_t, seed=seed, progress=progress, echo=echo, device=device)
        seconds["template"] = time.perf_counter() - t0
        echo(f"fite fit: skinning {seconds['skinning']:.1f} s, template {seconds['template']:.1f} s "
             f"-> {out.template_path}")
    if build:
        info = {"built_by": "fite fit", "scan": str(scan), "body": body_from, "skinning": skin, "template": tpl,
                "test_frames_from": str(origin) if origin is not None else None}
        prev = out.info  # a second fit keeps the record of what the first one made
        out.write_info({**info, **{k: prev[k] for k in ("body", "skinning", "template")
                                   if info[k] == "kept" and k in prev}})
    return PreparedOutfit(folder, scan, frame, origin, body_from, skin, tpl, seconds)
