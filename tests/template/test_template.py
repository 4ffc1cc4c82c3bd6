"""Stage 1 tests: Broyden on analytic warps, extraction of a sphere, network init, aggregation,
checkpoint resume and the CLI end to end on a tiny subject."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fite.body import axis_angle_to_matrix
from fite.skinning import SkinningField
from fite.template import OccupancyNetwork, find_correspondences
from fite.template.extract import extract_levelset, farthest_point_sampling, signed_volume
from fite.template.train import aggregate_logits, max_logits
from fite.testing import template_config

ATOL_X = 1e-4  # metres: the 1e-5 residual criterion through a well-conditioned 3×3 warp


def _field(weights_fn, R: int = 16) -> SkinningField:
    """A synthetic field on the cube [-1, 1]³ (bbox side 2/1.1) from a function of cell centres."""
    half = 1.0 / 1.1
    bbox = torch.tensor([[-half] * 3, [half] * 3], dtype=torch.float64)
    c = (torch.arange(R, dtype=torch.float64) + 0.5) / R * 2 - 1  # cell centres in [-1, 1]
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    grid = weights_fn(torch.stack([x, y, z], -1)).permute(3, 0, 1, 2).float().contiguous()
    J = grid.shape[0]
    return SkinningField(grid=grid, bbox=bbox, canonical_pose=torch.zeros(J, 3, dtype=torch.float64),
                         body_hash="test", leg_angle_deg=15.0, joint_names=tuple(f"j{i}" for i in range(J)))


def _rigid(aa, t) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = axis_angle_to_matrix(torch.tensor(aa, dtype=torch.float64))
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _skin(field, x_c, B):
    w = field.query(x_c)
    T = (w @ B.float().reshape(-1, 16)).reshape(-1, 4, 4)
    return (T[:, :3, :3] @ x_c[:, :, None])[..., 0] + T[:, :3, 3]


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_broyden_rigid_one_bone_gives_exact_inverse(backend, rng):
    field = _field(lambda p: torch.stack([torch.ones(p.shape[:-1]), torch.zeros(p.shape[:-1])], -1))
    B = torch.stack([_rigid([0.3, -0.5, 0.2], [0.1, 0.05, -0.1]), torch.eye(4, dtype=torch.float64)])
    x_c = torch.from_numpy(rng.uniform(-0.5, 0.5, (200, 3))).float()
    x_d = _skin(field, x_c, B)
    c = find_correspondences(field, x_d[None], B[None], [0, 1], backend=backend)
    assert c.x_c.shape == (1, 200, 2, 3) and c.valid.dtype == torch.bool
    assert bool(c.valid.all())
    exact = (torch.linalg.inv(B[0])[:3, :3].float() @ x_d.T).T + torch.linalg.inv(B[0])[:3, 3].float()
    torch.testing.assert_close(c.x_c[0, :, 0], exact, atol=ATOL_X, rtol=0)
    torch.testing.assert_close(c.x_c[0, :, 1], exact, atol=ATOL_X, rtol=0)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_broyden_two_bone_blend_recovers_the_canonical_point(backend, rng):
    def weights(p):  # linear in x: trilinear interpolation reproduces it exactly
        w0 = (0.5 - 0.4 * p[..., 0]).clamp(0, 1)
        return torch.stack([w0, 1 - w0], -1)

    field = _field(weights)
    B = torch.stack([torch.eye(4, dtype=torch.float64), _rigid([0.0, 0.0, 0.6], [0.0, 0.1, 0.0])])
    x_c = torch.from_numpy(rng.uniform(-0.6, 0.6, (300, 3))).float()
    x_d = _skin(field, x_c, B)
    c = find_correspondences(field, x_d[None], B[None], [0, 1], backend=backend)
    err = (c.x_c[0] - x_c[:, None]).norm(dim=-1)
    assert bool(((err < ATOL_X) & c.valid[0]).any(-1).all())
    # every valid candidate really solves the warp
    fwd = _skin(field, c.x_c[0].reshape(-1, 3), B).reshape(300, 2, 3)
    res = (fwd - x_d[:, None]).norm(dim=-1)
    assert bool((res[c.valid[0]] < 2e-5).all())


def test_numba_and_torch_broyden_agree(rng):
    def weights(p):
        w0 = torch.sigmoid(4 * p[..., 1])
        return torch.stack([w0, 1 - w0], -1)

    field = _field(weights, R=24)
    B = torch.stack([_rigid([0.2, 0.1, 0.0], [0, 0, 0]), _rigid([0.0, -0.3, 0.4], [0.05, 0, 0])])
    x_d = torch.from_numpy(rng.uniform(-0.5, 0.5, (400, 3))).float()
    a = find_correspondences(field, x_d[None], B[None], [0, 1], backend="torch")
    b = find_correspondences(field, x_d[None], B[None], [0, 1], backend="numba")
    both = a.valid & b.valid
    assert float(both.float().mean()) > 0.9
    torch.testing.assert_close(a.x_c[both], b.x_c[both], atol=1e-4, rtol=0)


def test_extraction_of_a_sphere_gives_the_sphere():
    r = 0.6

    def logit_fn(p):
        return (r - np.linalg.norm(p, axis=1)) * 50.0

    m = extract_levelset(logit_fn, np.array([-1.0, -1.0, -1.0]), 2.0, resolution=64,
                         coarse_resolution=16)
    radii = np.linalg.norm(m.v, axis=1)
    assert abs(radii.mean() - r) < 2e-3 and radii.std() < 5e-3
    assert signed_volume(m.v, m.f) == pytest.approx(4 / 3 * math.pi * r**3, rel=0.02)
    assert m.num_evaluated < 65**3  # refinement only near the surface


def test_network_shapes_and_geometric_init_is_a_sphere():
    torch.manual_seed(0)  # the init and the probe points: independent of the tests that ran before
    cfg = template_config(width=64, depth=8, skip_layer=4)
    net = OccupancyNetwork(24, cfg)
    x = torch.randn(2, 500, 3)
    cond = torch.randn(2, 69)
    logit = net(x, cond)
    assert logit.shape == (2, 500) and logit.dtype == torch.float32
    r = x.norm(dim=-1)
    inside = logit > 0
    assert bool(inside[r < 0.5].all()) and not bool(inside[r > 2.0].any())
    # the initial field does not depend on the pose
    torch.testing.assert_close(net(x, torch.zeros(2, 69)), logit)


def test_aggregation_softmax_and_max():
    logit = torch.tensor([2.0, -1.0, 5.0, 0.0])
    owner = torch.tensor([0, 0, 1, 2])
    valid = torch.tensor([True, True, False, True])
    agg = aggregate_logits(logit, owner, valid, 4, 5.0)
    p = torch.sigmoid(logit[:2])
    a = torch.exp(5 * p)
    expect = (a * p).sum() / a.sum()
    assert float(torch.sigmoid(agg[0])) == pytest.approx(float(expect), rel=1e-5)
    assert float(agg[1]) < -15 and float(agg[3]) < -15  # no valid candidate: p = 0
    mx = max_logits(logit, owner, valid, 4)
    assert float(mx[0]) == 2.0 and math.isinf(float(mx[1]))


def test_farthest_point_sampling_is_deterministic_and_spread(rng):
    x = rng.random((2000, 3))
    a = farthest_point_sampling(x, 50)
    assert a[0] == 0 and len(set(a.tolist())) == 50
    np.testing.assert_array_equal(a, farthest_point_sampling(x, 50))


def test_per_step_batch_solves_all_frames_in_one_batched_call(rng):
    """The per-step path (one Broyden call over the step's frames) gives every start of every point,
    frame by frame, the same candidates as solving each frame alone."""
    import trimesh

    from fite.geometry.occupancy import OccupancyQuery
    from fite.template.correspondence import FieldSampler
    from fite.template.pool import TrainFrame, per_step_batch

    field = _field(lambda p: torch.stack([torch.ones(p.shape[:-1]), torch.zeros(p.shape[:-1])], -1))
    box = trimesh.creation.box(extents=(0.6, 0.6, 0.6))
    v, f = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)
    frames = []
    for k, aa in enumerate(([0.3, 0.0, 0.0], [0.0, -0.4, 0.1])):
        B = torch.stack([_rigid(aa, [0.0, 0.0, 0.0]), torch.eye(4, dtype=torch.float64)]).float()
        frames.append(TrainFrame(v, f, torch.zeros(2, 3), B, OccupancyQuery(v, f), str(k)))
    cfg = template_config(points_per_frame=40, global_points_per_frame=5, hand_handling=False)
    batch = per_step_batch(frames, [1, 0], FieldSampler(field), [0, 1], None, cfg,
                           torch.Generator().manual_seed(0))
    assert batch.num_points == 90 and len(batch.x_c) == 90 * 2  # every start kept, with its mask
    assert torch.equal(batch.frame, torch.arange(2).repeat_interleave(90))
    assert bool(batch.valid.all())  # a rigid warp: every start converges
    # frame of batch item 0 is frames[1]: its candidates map back onto its own posed points
    x_c = batch.x_c[:180].reshape(90, 2, 3)[:, 0]
    x_d = _skin(field, x_c, frames[1].B)
    back = _skin(field, x_c, frames[0].B)
    assert float((x_d - back).norm(dim=1).max()) > 1e-2  # the two frames really differ
    # pruned: both starts reach the same point of a rigid warp, so one candidate per point remains
    pruned = per_step_batch(frames, [1, 0], FieldSampler(field), [0, 1], None, cfg,
                            torch.Generator().manual_seed(0), prune=True)
    assert len(pruned.x_c) == 90 and bool(pruned.valid.all())
    assert torch.equal(pruned.owner, torch.arange(90))
    torch.testing.assert_close(pruned.x_c, batch.x_c.reshape(90, 2, 3)[:, 0], atol=1e-4, rtol=0)


def test_logit_scale_scales_the_output_and_keeps_the_level_set():
    a = OccupancyNetwork(24, template_config())
    b = OccupancyNetwork(24, template_config(logit_scale=10.0))
    b.load_state_dict(a.state_dict())
    x, cond = torch.randn(1, 100, 3), torch.zeros(1, 69)
    torch.testing.assert_close(b(x, cond), 10.0 * a(x, cond))


def test_extraction_caps_a_surface_that_reaches_the_cube():
    """A slab occupied up to the cube's faces still gives one closed genus-0 mesh (capped there)."""

    def logit_fn(p):
        return (0.5 - np.abs(p[:, 0])) * 50.0

    m = extract_levelset(logit_fn, np.array([-1.0, -1.0, -1.0]), 2.0, resolution=32,
                         coarse_resolution=16)
    e = np.sort(np.concatenate([m.f[:, [0, 1]], m.f[:, [1, 2]], m.f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert bool((counts == 2).all())  # closed
    assert len(m.v) - len(counts) + len(m.f) == 2  # Euler characteristic 2
    assert signed_volume(m.v, m.f) > 0


def test_cosine_learning_rate_schedule():
    """Cosine decay from lr to lr_final·lr over the run, a pure function of the step (resumable);
    ``none`` keeps the published constant rate; a bad schedule name is refused."""
    import dataclasses

    from fite.errors import ConfigError
    from fite.template.train import learning_rate

    cfg = dataclasses.replace(template_config(), steps=101, lr=1e-3, lr_decay="cosine", lr_final=0.1)
    lrs = [learning_rate(cfg, s) for s in range(cfg.steps)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4)
    assert lrs[50] == pytest.approx(1e-4 + 0.5 * (1e-3 - 1e-4))  # half way: the mean
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))
    assert learning_rate(dataclasses.replace(cfg, lr_decay="none"), 70) == 1e-3
    with pytest.raises(ConfigError, match="lr_decay"):
        dataclasses.replace(cfg, lr_decay="linear").validate()
    for bad in ({"lr": -1.0}, {"lr": 0.0}, {"grad_clip": 0.0}):
        with pytest.raises(ConfigError, match="expected > 0"):
            dataclasses.replace(cfg, **bad).validate()


def test_bfloat16_hidden_layers_stay_close_to_float32():
    """``hidden_bf16`` runs only the hidden products in bfloat16: logits and their gradients stay
    within a few per cent of float32, the output is float32, and ``auto`` resolves to a real
    precision; a bad name is refused."""
    from fite.template.network import bf16_available, resolve_precision

    torch.manual_seed(0)
    net = OccupancyNetwork(24, template_config(width=64, depth=6, skip_layer=3))
    x, cond = (torch.rand(1, 2000, 3) - 0.5), 0.1 * torch.randn(1, 69)
    ref = net(x, cond)
    g_ref = torch.autograd.grad(ref.sum(), net.layers[2].parametrizations.weight.original1)[0]
    net.hidden_bf16 = True
    low = net(x, cond)
    g_low = torch.autograd.grad(low.sum(), net.layers[2].parametrizations.weight.original1)[0]
    assert low.dtype == torch.float32
    low, ref = low.detach(), ref.detach()
    assert float((low - ref).abs().max()) < 0.02 * float(ref.abs().max())
    assert float((g_low - g_ref).norm() / g_ref.norm()) < 0.05
    assert not torch.equal(low, ref)  # the hidden layers really ran in bfloat16
    assert resolve_precision("auto") == ("bfloat16" if bf16_available() else "float32")
    assert resolve_precision("float32") == "float32"
    with pytest.raises(Exception, match="train_precision"):
        template_config(train_precision="half")


def _genus(m) -> float:
    e = np.unique(np.sort(np.concatenate([m.f[:, [0, 1]], m.f[:, [1, 2]], m.f[:, [2, 0]]]), 1), axis=0)
    return (2 - (len(m.v) - len(e) + len(m.f))) / 2


def test_filling_finger_boxes_removes_the_handle_of_two_joined_fingers():
    """Two bars along x joined at both ends (two fingers touching at the tip: a loop) make a handle;
    filling a box slice by slice to convex hulls removes it and leaves a loop outside the box alone.
    Two such rings joined by a bar: genus 2; with the upper ring's box filled: genus 1."""

    def segment_distance(p, a, b):
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
        return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)

    def ring(p, cy):
        c = [np.array(d) for d in ((-0.3, cy - 0.12, 0), (0.3, cy - 0.12, 0), (0.3, cy + 0.12, 0),
                                   (-0.3, cy + 0.12, 0))]
        return 0.05 - np.min([segment_distance(p, c[k], c[(k + 1) % 4]) for k in range(4)], axis=0)

    def logit_fn(p):
        p = p.astype(np.float64)
        bar = 0.05 - segment_distance(p, np.array([0.0, -0.3, 0.0]), np.array([0.0, 0.3, 0.0]))
        return (np.maximum.reduce([ring(p, 0.4), ring(p, -0.4), bar]) * 50).astype(np.float32)

    lower, side = np.array([-1.0, -1.0, -1.0]), 2.0
    plain = extract_levelset(logit_fn, lower, side, resolution=64, coarse_resolution=16)
    box = (np.array([-0.5, 0.1, -0.2]), np.array([0.5, 0.7, 0.2]))  # the upper ring
    filled = extract_levelset(logit_fn, lower, side, resolution=64, coarse_resolution=16,
                              fill_boxes=[box])
    assert _genus(plain) == 2 and _genus(filled) == 1
    assert signed_volume(filled.v, filled.f) > signed_volume(plain.v, plain.f)

    def rows(v):
        v = v[v[:, 1] < 0.0]
        return v[np.lexsort(v.T)]

    np.testing.assert_array_equal(rows(filled.v), rows(plain.v))  # the lower ring is untouched


def test_finger_boxes_as_corners_match_the_containment_test():
    from fite.template.hands import HandRegions

    h = HandRegions(palms=torch.tensor([[0.6, 0.4, 0.0], [-0.6, 0.4, 0.05]]),
                    box=torch.tensor([0.2, 0.08, 0.1]))
    rng = np.random.default_rng(0)
    p = rng.uniform([-1, 0.2, -0.2], [1, 0.6, 0.2], (20_000, 3))
    inside_boxes = np.zeros(len(p), bool)
    for lo, hi in h.boxes():
        inside_boxes |= np.all((p > lo) & (p < hi), axis=1)
    np.testing.assert_array_equal(inside_boxes, h.contains(torch.from_numpy(p).float()).numpy())


def test_hand_box_points_are_uniform_in_the_boxes_and_labelled_by_the_body(smpl_like):
    """A ``hand_box_fraction`` share of the near-hand pool lies in the finger boxes, labelled inside
    exactly where the minimal body is; the rest stays near the hand's surface."""
    from fite.geometry.occupancy import OccupancyQuery
    from fite.template.hands import hand_regions, hand_samples

    body = smpl_like
    cp = torch.zeros(body.num_joints, 3, dtype=torch.float64)
    cfg = template_config(hand_pool=4000, hand_box_fraction=0.25)
    regions = hand_regions(body, cp, cfg)
    if regions is None:
        pytest.skip("body without hand joints")
    hs = hand_samples(body, cp, regions, cfg, generator=torch.Generator().manual_seed(0))
    assert len(hs.x_c) == 4000
    box_pts = hs.x_c[3000:].double()
    assert bool(regions.contains(box_pts.float()).all())
    v = body.posed_vertices(cp).detach().numpy()
    truth = OccupancyQuery(v, body.faces.numpy()).inside(box_pts.numpy())
    np.testing.assert_array_equal(hs.label[3000:].numpy() > 0.5, truth)
    near = hs.x_c[:3000].double().numpy()
    from fite.geometry.knn import nearest

    d, _ = nearest(near, v)
    assert np.percentile(d, 95) < 4 * cfg.hand_sigma + 0.01  # near the hand, not spread in the box


def test_uniform_points_in_the_published_box_or_scaled_to_the_scan():
    """``global_box="fixed"``: the published [−1.8, 1.8]³ about the origin whatever the scan;
    ``scaled``: the scan's bbox centre ± global_scale × its largest half extent."""
    import trimesh

    from fite.geometry.occupancy import OccupancyQuery
    from fite.template.pool import TrainFrame, sample_points

    box = trimesh.creation.box(extents=(0.4, 1.0, 0.2))
    v = np.asarray(box.vertices, np.float64) + [0.5, 0.0, 0.0]
    f = np.asarray(box.faces, np.int64)
    fr = TrainFrame(v, f, torch.zeros(2, 3), torch.eye(4).expand(2, 4, 4), OccupancyQuery(v, f))
    fixed = sample_points(fr, 10, 4000, template_config(global_box="fixed"), torch.Generator().manual_seed(0))
    u = fixed[10:].double()
    assert float(u.abs().max()) <= 1.8 and float(u.abs().max()) > 1.79
    torch.testing.assert_close(u.mean(0), torch.zeros(3, dtype=torch.float64), atol=0.06, rtol=0)
    scaled = sample_points(fr, 10, 4000, template_config(global_box="scaled", global_scale=2.0),
                           torch.Generator().manual_seed(0))
    u = scaled[10:].double() - torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64)
    assert float(u.abs().max()) <= 1.0 + 1e-6 and float(u.abs().max()) > 0.99  # 2 × half of the 1 m extent
    for bad in ({"global_box": "round"}, {"global_half_extent": 0.0}, {"mesh_resolution": 24}):
        with pytest.raises(Exception, match="template"):
            template_config(**bad)
