"""The ``paper`` preset holds the published constants of every stage (method §2–§5, §8).

Each expected value is written out here from the method document, not read from fite's defaults, so a
change of a default that moves ``paper`` away from the published method fails this test. Where fite
keeps a deliberate deviation in ``paper`` (docs/paper-mapping.md §2), the published value is the
option's other setting and the test names it.
"""

from __future__ import annotations

import math

import pytest

from fite import config as run_config
from fite.avatar import config as avatar_config
from fite.skinning import config as skinning_config
from fite.template import config as template_config

SKINNING = {  # method §2.4, §8: PointInterpolant --depth 8 --gradientWeight 0.05, defaults otherwise
    "resolution": 256, "leg_angle_deg": 15.0, "value_weight": 1000.0, "gradient_weight": 0.05,
    "bilaplacian_weight": 1.0,
}

TEMPLATE = {
    # §3.4: 9 weight-normed linear layers 3 → 8×256 → 1, skip and the 69 → 8 pose embedding at layer 4
    "width": 256, "depth": 8, "skip_layer": 4, "cond_embed_dim": 8, "softplus_beta": 100.0,
    "init_radius": 1.0, "encoding": "none", "init": "sphere", "body_prior": 0.0, "logit_scale": 1.0,
    # §3.5: 9 starts (pelvis, hips, knees, shoulders, elbows), Broyden 50 iterations, 1e-5, 1
    "init_joints": ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder",
                    "right_shoulder", "left_elbow", "right_elbow"),
    "max_iterations": 50, "convergence": 1e-5, "divergence": 1.0,
    # §3.3: fresh samples and a Broyden solve every step; batch 8 × (5000 + 625) points, σ 0.025, ±1.8 m
    "correspondences": "per-step", "batch_size": 8, "points_per_frame": 5000, "global_points_per_frame": 625,
    "local_sigma": 0.025, "global_box": "fixed", "global_half_extent": 1.8,
    # §3.6: finger boxes 0.2 × 0.08 × 0.1 m, near-hand vertices 3 cm inside, σ 0.005, ~1440 points a step
    "hand_handling": True, "hand_box": (0.2, 0.08, 0.1), "hand_margin": 0.03, "hand_sigma": 0.005,
    "hand_points": 1440, "hand_box_fraction": 0.0,
    # §3.7: softmax aggregation ×5, Adam 1e-3 constant, clip 0.1, 8000 (+1) steps, float32
    "soft_blend": 5.0, "lr": 1e-3, "lr_decay": "none", "grad_clip": 0.1, "steps": 8000,
    "train_precision": "float32", "checkpoint_every": 1000,
    # §3.8: MISE from 32³, the 256 mesh for the posmaps, 50 000 FPS points of the 512 mesh
    "coarse_resolution": 32, "mesh_resolution": 256, "resolution": 512, "num_points": 50_000,
    "fill_finger_gaps": False,
}

AVATAR = {
    # §4.1–§4.3: 4 views of 256² posmaps, 50 000 template points, every scan point, the Da-pose at 15°
    "method": "fite", "posmap_size": 256, "num_points": 50_000, "scan_points": 0, "leg_angle_deg": 15.0,
    # §4.4: U-Net nf 16, 64 pose channels (16 per view), 64 geometric, decoder 256 wide, corrector 64
    "nf": 16, "c_pose": 64, "c_geom": 64, "hidden": 256, "corrector_hidden": 64, "use_dropout": False,
    # §4.5: residual ×0.01, pre-deformation ×0.005, features N(0, 0.01²)
    "residual_scaling": 0.01, "predeform": True, "predeform_scaling": 0.005, "feature_init_std": 0.01,
    "novelty_gate": False, "output_normals": "decoder",
    # §4.6: weights and schedules, Adam 3e-4 / 5e-4, 401 epochs of batch 4
    "w_s2m": 1e4, "w_m2s": 1e4, "w_normal": 1.0, "w_rgl": 2000.0, "w_latent": 1.0,
    "normal_start_epoch": 250, "decay_start": 250, "decay_every": 400, "rise_every": 400,
    "lr": 3e-4, "lr_geomfeat": 5e-4, "epochs": 401, "batch_size": 4,
    # POP's single-scan fitting recipe (§7.2): 401 iterations
    "fit_iterations": 401,
}


def _check(cfg, expected: dict[str, object]) -> None:
    wrong = {k: (getattr(cfg, k), v) for k, v in expected.items()
             if not (getattr(cfg, k) == v or (isinstance(v, float) and math.isclose(getattr(cfg, k), v)))}
    assert not wrong, f"paper preset differs from the published constants (fite, published): {wrong}"


@pytest.mark.parametrize(("module", "expected"), [(skinning_config, SKINNING), (template_config, TEMPLATE),
                                                   (avatar_config, AVATAR)],
                         ids=["skinning", "template", "avatar"])
def test_stage_paper_preset_is_the_published_method(module, expected):
    _check(module.PRESETS["paper"](), expected)


def test_the_run_paper_preset_composes_the_stage_presets():
    cfg = run_config.PRESETS["paper"]()
    _check(cfg.skinning, SKINNING)
    _check(cfg.template, TEMPLATE)
    _check(cfg.avatar, AVATAR)


def test_the_cpu_presets_keep_fites_speed_ups():
    """fite's own speed-ups stay named: the pool of correspondences and the body-scaled box in every CPU
    preset, one extraction serving mesh and points."""
    for name in ("tiny", "demo", "cpu-small"):
        cfg = template_config.PRESETS[name]()
        assert (cfg.correspondences, cfg.global_box, cfg.mesh_resolution) == ("pool", "scaled", None), name
