"""GPU check: CPU/GPU agreement, ``paper`` step times, inference rate, memory and the projected paper run.

Usage::

    python benchmarks/gpu_check.py [--device cuda] [--subject DIR] [--tiny] [--variants] [--json OUT]

Needs torch, numpy, scipy, numba, trimesh, libigl and pykdtree (no Anny, no pymeshlab): the default
subject is fite's synthetic SMPL-like test body (24 joints) posed at random, its scans the posed body
mesh; ``--subject`` takes a subject folder prepared on a CPU instead (``body.npz``, ``fite/skinning.npz``,
``fite/template.npz``, ``train/``). Prints one JSON object:

- ``agreement``: each network's forward (OccupancyNetwork, AvatarModel, PopModel) on ``--device`` against
  the CPU with the same weights and inputs, float32, as the largest difference relative to the largest
  CPU value (goal ≤ 1e-5); one training step's loss of each stage (≤ 1e-4 relative); the posmaps; the
  Broyden candidates of the same points (validity agreement, largest distance where both are valid);
  the skinning field solved on both (largest weight difference, ≤ 1e-5). On ``--device cpu`` the
  device is the CPU itself.
- ``template``: a stage-1 step at the ``paper`` preset, with the published per-step correspondences and
  with fite's pool (network step only), seconds.
- ``avatar``: a stage-2 training step at ``paper`` (batch 4, 256² posmaps, 50k points) and inference
  frames/s at 50k points, for FITE and POP; with ``--variants`` also FITE's step with the bfloat16
  autocast forward and through torch.compile (and the compilation's seconds), the two switches of
  ``AvatarConfig`` that no preset turns on until they measurably pay; ``peak_memory_gb`` (CUDA only); ``gpu_utilisation``:
  nvidia-smi samples during the stage-2 steps (CUDA only).
- ``snarf``: a SNARF training step at its ``paper`` preset (SNARF's CAPE settings) and its first step's
  loss on the CPU against the device's;
- ``projected_paper_run_h``: stages 0–2 of ``paper`` for three outfits of 60 training frames (+4
  calibration) from these step times (8000 template steps per outfit, 401 epochs of 192 frames / 4).

``--tiny`` shrinks every size (the test suite runs it with ``--device cpu`` so the script stays ready).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import time_median  # noqa: E402

from fite import runtime  # noqa: E402
from fite.avatar import config as avatar_config  # noqa: E402
from fite.template import config as template_config  # noqa: E402


def _relative(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest |a − b| over the largest |b| (b: the CPU value)."""
    b = b.detach().double().cpu()
    return float((a.detach().double().cpu() - b).abs().max() / b.abs().max().clamp_min(1e-30))


def _synced(fn):
    def run():
        out = fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        return out
    return run


# ------------------------------------------------------------------------------------------ subject
def _subject(folder: Path | None, tiny: bool, work: Path) -> Path:
    """A stage-1/2 subject folder: the given one, or the synthetic body posed at random."""
    from fite.testing import smpl_like_body, write_template_subject

    if folder is not None:
        return folder
    return write_template_subject(work / "subject", smpl_like_body(), frames=4 if tiny else 8,
                                  resolution=32 if tiny else 64)


def _template_cfg(tiny: bool) -> template_config.TemplateConfig:
    cfg = template_config.paper()
    if tiny:
        cfg = dataclasses.replace(cfg, width=32, depth=4, skip_layer=2, batch_size=2, points_per_frame=300,
                                  global_points_per_frame=40, hand_points=50, hand_pool=2000, pool_points=2000)
    return cfg


def _avatar_cfg(tiny: bool, method: str = "fite") -> avatar_config.AvatarConfig:
    cfg = avatar_config.with_method(avatar_config.paper(), method)
    if tiny:
        cfg = dataclasses.replace(cfg, posmap_size=32, num_points=1000, uv_size=32, uv_query_size=64, nf=4,
                                  c_pose=16, c_geom=16, hidden=32, corrector_hidden=16, batch_size=2)
    return cfg


# ------------------------------------------------------------------------------------------ stage 1
class _Stage1:
    """Everything one stage-1 step needs, for one device."""

    def __init__(self, subject_dir: Path, cfg, device: torch.device) -> None:
        from fite.data import NEEDS, Subject
        from fite.skinning import load_skinning_field
        from fite.template.build import prepare_frames
        from fite.template.correspondence import FieldSampler, init_joint_indices
        from fite.template.hands import hand_regions, hand_samples

        subject = Subject(subject_dir)
        self.body, self.cfg, self.device = subject.body, cfg, device
        self.field = load_skinning_field(subject.skinning_path, body=self.body)
        frames = list(subject.iter_frames("train", needs=NEEDS["template"]))
        self.frames = prepare_frames(self.body, self.field, frames, cfg)
        self.sampler = FieldSampler(self.field)
        self.init_idx = init_joint_indices(self.body.joint_names, cfg.init_joints)
        cp = self.field.canonical_pose.double()
        self.hands = hand_regions(self.body, cp, cfg)
        self.hs = hand_samples(self.body, cp, self.hands, cfg, generator=torch.Generator().manual_seed(2)) \
            if self.hands is not None else None

    def model(self, seed: int = 0):
        from fite.template.network import OccupancyNetwork, make_optimiser, pose_condition

        torch.manual_seed(seed)
        model = OccupancyNetwork(self.body.num_joints, self.cfg, centre=self.field.centre.float(),
                                 side=self.field.side).to(self.device)
        cond = pose_condition(torch.stack([f.pose for f in self.frames])).float().to(self.device)
        return model, make_optimiser(model, self.cfg), cond

    def items(self) -> list[int]:
        return [k % len(self.frames) for k in range(self.cfg.batch_size)]

    def per_step_batch(self, seed: int = 0):
        from fite.template.pool import per_step_batch

        return per_step_batch(self.frames, self.items(), self.sampler, self.init_idx, self.hands, self.cfg,
                              torch.Generator().manual_seed(seed), device=self.device)

    def hand_batch(self):
        if self.hs is None:
            return None, None
        n = len(self.items()) * self.cfg.hand_points
        pick = torch.randint(len(self.hs.x_c), (n,), generator=torch.Generator().manual_seed(3))
        return self.hs.x_c[pick].to(self.device), self.hs.label[pick].to(self.device)

    def step(self, model, opt, cond, batch):
        from fite.template.train import step_loss

        hx, hl = self.hand_batch()
        items = torch.tensor(self.items(), device=self.device)
        loss, parts = step_loss(model.flat, batch, cond[items], hx, hl, self.cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), self.cfg.grad_clip)
        opt.step()
        return loss


def _template_times(s1: _Stage1, repeats: int) -> dict:
    from fite.template.pool import batch_to, build_pool, draw_batch

    model, opt, cond = s1.model()
    per_step = time_median(_synced(lambda: s1.step(model, opt, cond, s1.per_step_batch())), repeats=repeats)
    pool_cfg = dataclasses.replace(s1.cfg, correspondences="pool", prune=True)
    t0 = __import__("time").perf_counter()
    pools = build_pool(s1.frames, s1.sampler, s1.init_idx, s1.hands, pool_cfg, seed=7, device=s1.device)
    pool_s = __import__("time").perf_counter() - t0
    gen = torch.Generator().manual_seed(5)
    pooled = time_median(_synced(lambda: s1.step(model, opt, cond,
                                                 batch_to(draw_batch(pools, s1.items(), pool_cfg, gen), s1.device))),
                         repeats=repeats)
    return {"per_step_s": per_step, "pool_step_s": pooled, "pool_build_s_per_frame": pool_s / len(s1.frames),
            "batch": s1.cfg.batch_size, "points": s1.cfg.points_per_frame + s1.cfg.global_points_per_frame}


# ------------------------------------------------------------------------------------------ stage 2
def _avatar_parts(subject_dir: Path, cfg, device: torch.device, seed: int = 0):
    from fite.avatar.io import standin_template, subject_data
    from fite.avatar.pop import build_pop_subject
    from fite.avatar.train import new_state
    from fite.data import Subject

    body = Subject(subject_dir).body
    if cfg.method == "pop":
        sd = build_pop_subject("check", body, cfg)
    else:
        tpl_path = Subject(subject_dir).template_path
        tpl = dict(np.load(tpl_path)) if tpl_path.is_file() and len(np.load(tpl_path)["verts_downsampled"]) \
            >= cfg.num_points else standin_template(body, cfg.num_points)
        sd = subject_data("check", body, tpl, cfg)
    state = new_state(cfg, 1, seed=seed, device=device)
    return body, sd.to(device), state


def _scans(sd, batch: int, n: int, device) -> list[tuple[torch.Tensor, torch.Tensor]]:
    g = torch.Generator().manual_seed(11)
    pts = sd.points.cpu()
    out = []
    for _ in range(batch):
        x = pts[torch.randint(len(pts), (n,), generator=g)] + 0.01 * torch.randn(n, 3, generator=g)
        nrm = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
        out.append((x.to(device), nrm.to(device)))
    return out


def _avatar_step(cfg, sd, state, poses, scans):
    from fite.avatar.losses import avatar_losses
    from fite.avatar.model import prepare_inputs

    ids = torch.zeros(len(poses), dtype=torch.long, device=poses.device)
    posmaps, grid, p, M = prepare_inputs([sd], ids.tolist(), poses)
    g = state.features(ids)
    out = state.model(posmaps, grid, g, p, M)
    terms = avatar_losses(out, g, scans, cfg, 0)
    state.optimiser.zero_grad(set_to_none=True)
    terms.total.backward()
    state.optimiser.step()
    return terms.total


def _poses(body, batch: int, device) -> torch.Tensor:
    from fite.testing import random_pose

    return random_pose(body.num_joints, batch=batch, scale=0.5, rng=np.random.default_rng(4)).float().to(device)


def _avatar_method_times(subject_dir: Path, tiny: bool, device: torch.device, repeats: int, method: str,
                         variants: bool = False) -> dict:
    """One method's stage-2 training step (the preset's points) and inference (FITE at 50k points); with
    ``variants``, FITE's step also in bfloat16 and compiled (:func:`_variant_times`)."""
    from fite.avatar.model import prepare_inputs

    cfg = _avatar_cfg(tiny, method)
    body, sd, state = _avatar_parts(subject_dir, cfg, device)
    poses = _poses(body, cfg.batch_size, device)
    scans = _scans(sd, cfg.batch_size, 2000 if tiny else 40_000, device)
    state.model.train()
    step = time_median(_synced(lambda: _avatar_step(cfg, sd, state, poses, scans)), repeats=repeats)
    if method == "fite":  # inference at 50k points whatever the training count
        cfg = dataclasses.replace(cfg, num_points=1000 if tiny else 50_000)
        _, sd, _ = _avatar_parts(subject_dir, cfg, device)
    g = torch.zeros(len(poses), *state.features.g.shape[1:-1], sd.points.shape[0] if method == "fite"
                    else state.features.g.shape[-1], device=device)
    state.model.eval()

    @torch.no_grad()
    def infer():
        posmaps, grid, p, M = prepare_inputs([sd], [0] * len(poses), poses)
        return state.model(posmaps, grid, g, p, M).x

    t = time_median(_synced(infer), repeats=repeats)
    out = {"train_step_s": step, "batch": len(poses), "points": int(sd.points.shape[0]),
           "inference_frames_per_s": len(poses) / t}
    if variants and method == "fite":
        out.update(_variant_times(subject_dir, tiny, device, repeats))
    return out


def _variant_times(subject_dir: Path, tiny: bool, device: torch.device, repeats: int) -> dict:
    """FITE's training step with the bfloat16 autocast forward and through torch.compile (the stage-2
    ``train_precision`` and ``compile`` switches), with the seconds the compilation took."""
    import time

    from fite.avatar.losses import avatar_losses
    from fite.avatar.model import prepare_inputs
    from fite.avatar.train import training_forward

    res = {}
    for key, change in (("bf16_train_step_s", {"train_precision": "bfloat16"}),
                        ("compiled_train_step_s", {"compile": True})):
        cfg = dataclasses.replace(_avatar_cfg(tiny), **change)
        body, sd, state = _avatar_parts(subject_dir, cfg, device)
        poses = _poses(body, cfg.batch_size, device)
        scans = _scans(sd, cfg.batch_size, 2000 if tiny else 40_000, device)
        forward = training_forward(state, cfg, None, device)
        ids = torch.zeros(len(poses), dtype=torch.long, device=device)

        def step(cfg=cfg, sd=sd, state=state, poses=poses, scans=scans, forward=forward, ids=ids):
            posmaps, grid, p, M = prepare_inputs([sd], ids.tolist(), poses)
            out, g = forward(posmaps, grid, ids, p, M)
            terms = avatar_losses(out, g, scans, cfg, 0)
            state.optimiser.zero_grad(set_to_none=True)
            terms.total.backward()
            state.optimiser.step()

        t0 = time.perf_counter()
        _synced(step)()
        first = time.perf_counter() - t0
        res[key] = time_median(_synced(step), repeats=repeats, warmup=0)
        if change.get("compile"):
            res["compile_first_step_s"] = first
    return res


def _avatar_times(subject_dir: Path, tiny: bool, device: torch.device, repeats: int, variants: bool) -> dict:
    return {m: _avatar_method_times(subject_dir, tiny, device, repeats, m, variants) for m in ("fite", "pop")}


# ------------------------------------------------------------------------------------------ SNARF
def _snarf_times(subject_dir: Path, tiny: bool, device: torch.device, repeats: int) -> dict:
    """A SNARF training step at its ``paper`` preset (``tiny``: the tests' preset) on ``device``, and the
    same first step's loss on the CPU and on the device (relative difference)."""
    from fite.data import NEEDS, Subject
    from fite.template.snarf import SnarfTraining, snarf_train_frames
    from fite.template.snarf_run import PRESETS, canonical_cube

    cfg = PRESETS["tiny" if tiny else "paper"]()
    subject = Subject(subject_dir)
    scans = list(subject.iter_frames("train", needs=NEEDS["template"]))
    settings = dataclasses.replace(cfg.settings(), bootstrap_steps=1)
    tf, _ = snarf_train_frames(subject.body, scans, settings)
    centre, side = canonical_cube(subject.body, settings.leg_angle_deg)

    def start(dev):
        return SnarfTraining.start(subject.body, tf, cfg.template_config(), settings, centre=centre, side=side,
                                   generator=torch.Generator().manual_seed(0), device=dev)

    first = {dev.type: start(dev).step_once()["loss"] for dev in {torch.device("cpu"), device}}
    run = start(device)
    run.step_once()  # past the bootstrap: the steady step
    step = time_median(_synced(run.step_once), repeats=repeats)
    return {"train_step_s": step, "batch": cfg.batch_size, "points": cfg.points_per_frame + cfg.global_points_per_frame,
            "first_loss_relative": abs(first[device.type] - first["cpu"]) / abs(first["cpu"])}


# ------------------------------------------------------------------------------------------ agreement
def _agreement(subject_dir: Path, tiny: bool, device: torch.device) -> dict:
    """Same weights and inputs on the CPU and on ``device``."""
    from fite.skinning import SkinningConfig, solve_skinning_field

    cpu = torch.device("cpu")
    out: dict[str, float] = {}
    tcfg = _template_cfg(tiny)
    a, b = _Stage1(subject_dir, tcfg, cpu), _Stage1(subject_dir, tcfg, device)
    (ma, oa, ca), (mb, ob, cb) = a.model(), b.model()
    batch = a.per_step_batch(seed=1)
    from fite.template.pool import batch_to

    with torch.no_grad():
        out["occupancy_forward"] = _relative(mb.flat(batch.x_c.to(device), cb, batch.frame.to(device)),
                                             ma.flat(batch.x_c, ca, batch.frame))
    out["template_step_loss"] = _relative(b.step(mb, ob, cb, batch_to(batch, device)), a.step(ma, oa, ca, batch))
    solved = b.per_step_batch(seed=1)  # the same points (drawn on the CPU), Broyden on the device
    both = batch.valid & solved.valid.cpu()
    out["broyden_valid_agreement"] = float((batch.valid == solved.valid.cpu()).double().mean())
    out["broyden_candidates_max_abs_m"] = float((solved.x_c.cpu() - batch.x_c)[both].abs().max())
    for method in ("fite", "pop"):
        cfg = _avatar_cfg(True, method) if tiny else _avatar_cfg(False, method)
        body, sd_a, st_a = _avatar_parts(subject_dir, cfg, cpu)
        _, sd_b, st_b = _avatar_parts(subject_dir, cfg, device)
        poses = _poses(body, cfg.batch_size, cpu)
        st_a.model.eval()
        st_b.model.eval()
        from fite.avatar.model import prepare_inputs

        with torch.no_grad():
            ids = [0] * len(poses)
            ia = prepare_inputs([sd_a], ids, poses)
            ib = prepare_inputs([sd_b], ids, poses.to(device))
            ga = st_a.features(torch.zeros(len(poses), dtype=torch.long))
            xa = st_a.model(*ia[:2], ga, *ia[2:]).x
            xb = st_b.model(*ib[:2], ga.to(device), *ib[2:]).x
        out[f"{method}_forward"] = _relative(xb, xa)
        out[f"{method}_posmaps"] = _relative(ib[0], ia[0])
        st_a.model.train()
        st_b.model.train()
        scans = _scans(sd_a, cfg.batch_size, 1000 if tiny else 20_000, cpu)
        la = _avatar_step(cfg, sd_a, st_a, poses, scans)
        lb = _avatar_step(cfg, sd_b, st_b, poses.to(device), [(x.to(device), n.to(device)) for x, n in scans])
        out[f"{method}_step_loss"] = _relative(lb, la)
    body = a.body
    scfg = SkinningConfig(resolution=32 if tiny else 64)
    fa = solve_skinning_field(body, scfg).field
    fb = solve_skinning_field(body.to(device), scfg).field
    out["skinning_field_max_abs"] = float((fb.grid.double().cpu() - fa.grid.double()).abs().max())
    return out


# ------------------------------------------------------------------------------------------ main
class _Utilisation:
    """nvidia-smi utilisation samples (every 200 ms) while the context is open; empty without nvidia-smi."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self._proc = None

    def __enter__(self):
        if shutil.which("nvidia-smi") and torch.cuda.is_available():
            self._proc = subprocess.Popen(["nvidia-smi", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits",
                                           "-lms", "200"], stdout=subprocess.PIPE, text=True)
            self._thread = threading.Thread(target=self._read, daemon=True)
            self._thread.start()
        return self

    def _read(self) -> None:
        for line in self._proc.stdout:
            try:
                self.samples.append(float(line.split(",")[0]))
            except ValueError:
                pass

    def __exit__(self, *exc) -> None:
        if self._proc is not None:
            self._proc.terminate()
            self._proc.wait(timeout=5)

    def summary(self) -> dict | None:
        if not self.samples:
            return None
        s = np.asarray(self.samples)
        return {"mean_pct": float(s.mean()), "p50_pct": float(np.median(s)), "samples": len(s)}


def projected_hours(template: dict, avatar: dict, skinning_s: float, outfits: int = 3,
                    train_frames: int = 64) -> float:
    """Stages 0–2 of ``paper`` for ``outfits`` outfits: one skinning solve, 8000 per-step template steps per
    outfit, 401 epochs over every outfit's frames in batches of 4."""
    steps2 = 401 * (outfits * train_frames // avatar["fite"]["batch"])
    return (skinning_s + outfits * 8000 * template["per_step_s"] + steps2 * avatar["fite"]["train_step_s"]) / 3600


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto", help="auto|cpu|cuda[:i] (default auto)")
    ap.add_argument("--subject", type=Path, help="a subject folder prepared on a CPU (default: synthetic)")
    ap.add_argument("--tiny", action="store_true", help="tiny sizes (the test suite's CPU run)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats per case (median)")
    ap.add_argument("--json", type=Path, help="also write the result to this file")
    ap.add_argument("--variants", action="store_true",
                    help="also time FITE's stage-2 step in bfloat16 and through torch.compile (minutes on a CPU)")
    args = ap.parse_args(argv)
    runtime.setup()
    device = runtime.resolve_device(args.device)
    from fite.machine import machine_line

    result: dict = {"machine": machine_line(), "device": str(device), "torch": torch.__version__,
                    "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None}
    with tempfile.TemporaryDirectory() as tmp:
        subject = _subject(args.subject, args.tiny, Path(tmp))
        result["agreement"] = _agreement(subject, args.tiny, device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        result["template"] = _template_times(_Stage1(subject, _template_cfg(args.tiny), device), args.repeats)
        with _Utilisation() as util:
            result["avatar"] = _avatar_times(subject, args.tiny, device, args.repeats, args.variants)
        result["gpu_utilisation"] = util.summary()
        result["snarf"] = _snarf_times(subject, args.tiny, device, args.repeats)
        if device.type == "cuda":
            result["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 1024**3
        from fite.skinning import SkinningConfig, solve_skinning_field
        from fite.testing import smpl_like_body

        body = smpl_like_body().to(device)
        res = 32 if args.tiny else 128
        t = time_median(_synced(lambda: solve_skinning_field(body, SkinningConfig(resolution=res))), repeats=1,
                        warmup=0)
        result["skinning_s"] = {f"{res}^3": t}
        result["projected_paper_run_h"] = projected_hours(result["template"], result["avatar"],
                                                          t * (256 / res) ** 3)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return result


if __name__ == "__main__":
    main()
