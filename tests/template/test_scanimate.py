"""SCANimate's pieces against independent computations, and ``fite train RUN --method scanimate`` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import yaml

from fite.cli import main
from fite.template.scanimate import (
    LocalPoseSDF,
    ScanimateSettings,
    _sdf_and_gradient,
    canonicalise,
    pose_quaternions,
    repose,
    traverse_map,
)
from fite.testing import tiny_body, write_template_subject


def _random_rigid(J: int, rng: np.random.Generator) -> torch.Tensor:
    from fite.body.rotations import axis_angle_to_matrix

    B = torch.eye(4, dtype=torch.float64).repeat(J, 1, 1)
    B[:, :3, :3] = axis_angle_to_matrix(torch.from_numpy(rng.normal(0, 0.6, (J, 3))))
    B[:, :3, 3] = torch.from_numpy(rng.normal(0, 0.2, (J, 3)))
    return B


def test_canonicalise_inverts_the_blended_transform_and_normals_follow_the_rotation():
    rng = np.random.default_rng(0)
    J, P = 5, 200
    B = _random_rigid(J, rng)
    w = torch.softmax(torch.from_numpy(rng.normal(0, 2, (P, J))), -1)
    x_c = torch.from_numpy(rng.normal(0, 0.5, (P, 3)))
    x_p = repose(w, B, x_c)
    # brute force: each point's blended matrix, inverted by numpy
    T = np.einsum("pj,jab->pab", w.numpy(), B.numpy())
    expect = np.stack([np.linalg.solve(T[i], np.r_[x_p[i].numpy(), 1.0])[:3] for i in range(P)])
    back, _ = canonicalise(w, B, x_p)
    np.testing.assert_allclose(back.numpy(), expect, atol=1e-9)
    np.testing.assert_allclose(back.numpy(), x_c.numpy(), atol=1e-9)
    # one bone (a rigid transform): canonical normals are the inverse rotation of the posed ones
    one = torch.zeros(P, J, dtype=torch.float64)
    one[:, 2] = 1.0
    n_p = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(P, 3))), dim=-1)
    _, n_c = canonicalise(one, B, repose(one, B, x_c), n_p)
    np.testing.assert_allclose(n_c.numpy(), (B[2, :3, :3].T @ n_p.T).T.numpy(), atol=1e-9)


def test_traverse_map_reaches_the_joints_within_n_steps_of_the_tree():
    parents = np.array([-1, 0, 1, 2, 3, 0, 5])  # a chain 0-1-2-3-4 and a branch 0-5-6
    m = traverse_map(parents, 2)
    # breadth-first distances, computed independently of the matrix powers
    J = len(parents)
    nbr = {j: set() for j in range(J)}
    for j, p in enumerate(parents):
        if p >= 0:
            nbr[j].add(p)
            nbr[p].add(j)
    for a in range(J):
        dist, frontier = {a: 0}, [a]
        while frontier:
            frontier = [n for f in frontier for n in nbr[f] if n not in dist and not dist.update({n: dist[f] + 1})]
        reach = {b for b, d in dist.items() if d <= 2}
        assert set(np.flatnonzero(m[a].numpy() > 0)) == reach
        np.testing.assert_allclose(m[a].sum().item(), 1.0, atol=1e-6)


def test_pose_quaternions_are_zero_at_rest_and_match_a_known_rotation():
    pose = torch.zeros(4, 3, dtype=torch.float64)
    assert pose_quaternions(pose).abs().max() == 0
    pose[2] = torch.tensor([np.pi / 2, 0, 0])
    q = pose_quaternions(pose)
    assert q.shape == (3, 4)
    np.testing.assert_allclose(q[1].numpy(), [np.cos(np.pi / 4) - 1, np.sin(np.pi / 4), 0, 0], atol=1e-6)


def test_sdf_starts_near_the_geometric_sphere_for_every_pose():
    """IGR's geometric init: about |x − c| − r (negative at the centre, positive at the cube's corners),
    and the same field for every pose (the pose columns start at zero)."""
    torch.manual_seed(0)
    s = ScanimateSettings(sdf_width=256, sdf_depth=4, sdf_skip=3, init_radius=0.5)
    centre, side = torch.tensor([0.1, 0.9, 0.0]), 2.0
    sdf = LocalPoseSDF(4, np.array([-1, 0, 0, 1]), s, centre=centre, side=side)
    x = centre + 2 * torch.rand(2000, 3) - 1
    w = torch.softmax(torch.randn(2000, 4), -1)
    with torch.no_grad():
        f_rest = sdf(x, sdf.pose_feature(w, torch.zeros(3, 4)))
        f_posed = sdf(x, sdf.pose_feature(w, torch.randn(3, 4) * 0.3))
        corners = centre + torch.tensor([[a, b, c] for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=torch.float32)
        f_corner = sdf(corners, torch.zeros(8, 12))
        f_centre = sdf(centre[None], torch.zeros(1, 12))
    torch.testing.assert_close(f_posed, f_rest, rtol=0, atol=1e-6)
    sphere = (x - centre).norm(dim=-1) - 0.5 * side / 2
    assert np.corrcoef(f_rest.numpy(), sphere.numpy())[0, 1] > 0.9
    assert f_centre.item() < 0 < f_corner.min().item()


def test_sdf_gradient_through_the_local_pose_feature_matches_finite_differences():
    """The Eikonal and normal terms' gradient includes the path through the forward weights."""
    from fite.template.scanimate import ScanimateModel

    torch.manual_seed(0)
    body = tiny_body()
    s = ScanimateSettings(skin_width=16, skin_depth=2, latent_dim=4, sdf_width=32, sdf_depth=3, sdf_skip=2)
    model = ScanimateModel(body, s, 1, centre=torch.tensor([0.0, 0.6, 0.0]), side=1.6).double()
    with torch.no_grad():  # give the pose feature weight, so the weights' path matters
        v = model.sdf.layers[0].parametrizations.weight.original1
        v[:, -model.sdf.pose_dim:] = 0.3 * torch.randn_like(v[:, -model.sdf.pose_dim:])
    q = (torch.randn(body.num_joints - 1, 4) * 0.3).double()
    x = (torch.rand(20, 3) - 0.5).double() + torch.tensor([0.0, 0.6, 0.0], dtype=torch.float64)
    _, g = _sdf_and_gradient(model, x, q)

    def f_of(p):
        return model.sdf(p, model.sdf.pose_feature(model.forward_skin(p), q))

    eps = 1e-6
    fd = torch.stack([(f_of(x + eps * e) - f_of(x - eps * e)) / (2 * eps) for e in torch.eye(3, dtype=x.dtype)], -1)
    torch.testing.assert_close(g.detach(), fd, rtol=1e-5, atol=1e-7)
    assert (g.detach() - fd).abs().max() < 1e-6 * max(1.0, fd.abs().max().item())


@pytest.fixture
def scanimate_subject(tmp_path):
    return write_template_subject(tmp_path / "data" / "tights", tiny_body(), frames=3)


def test_frames_in_the_root_frame_do_not_depend_on_the_root_rotation():
    """A scan and its pose turned together about the root joint give the same prepared frame (points,
    normals, posed body, bone transforms), and ``root_free`` undoes exactly what the root rotation does."""
    from fite.data import ScanFrame
    from fite.template.scanimate import root_free, scanimate_frames

    body = tiny_body()
    rng = np.random.default_rng(3)
    pose = torch.from_numpy(rng.normal(0, 0.3, (body.num_joints, 3)))
    turned = pose.clone()
    turned[0] = torch.tensor([0.2, 1.1, -0.3], dtype=torch.float64)
    local, R, j0 = root_free(body, turned)
    v_turned = body.posed_vertices(turned).double()
    np.testing.assert_allclose(((v_turned - j0) @ R + j0).numpy(), body.posed_vertices(local).double().numpy(),
                               atol=1e-12)
    t = np.array([0.3, 0.0, -1.2])
    faces = body.faces.numpy()

    def frame(p):
        return ScanFrame(pose=p.numpy(), transl=t, scan_v=body.posed_vertices(p).double().numpy() + t, scan_f=faces)

    cp = body.canonical_pose(30.0).double()
    a, b = (scanimate_frames(body, [frame(p)], cp, samples=500, seed=0)[0] for p in (pose, turned))
    pose_as_turned = pose.clone()
    pose_as_turned[0] = 0.0
    c = scanimate_frames(body, [frame(pose_as_turned)], cp, samples=500, seed=0)[0]
    for x, y in ((a, c), (b, c)):  # the same local pose under three root rotations (c: none)
        for name in ("points", "normals", "body_posed", "B"):
            np.testing.assert_allclose(getattr(x, name).numpy(), getattr(y, name).numpy(), atol=1e-5)
    world = scanimate_frames(body, [frame(turned)], cp, samples=500, seed=0, remove_root=False)[0]
    assert (world.points - b.points).abs().max() > 0.05  # without it, the turned scan stays turned


def test_a_run_config_from_before_the_root_frame_loads_as_it_was_trained(tmp_path):
    """Written configs carry every key; one without ``remove_root``/``lr_schedule`` is an earlier run's."""
    import dataclasses

    from fite.template.scanimate_run import ScanimateConfig, load_scanimate_config

    path = tmp_path / "config.yaml"
    old = {k: v for k, v in dataclasses.asdict(ScanimateConfig()).items() if k not in ("remove_root", "lr_schedule")}
    path.write_text(yaml.safe_dump({"method": "scanimate", "scanimate": old, "subjects": []}))
    cfg, _ = load_scanimate_config(path)
    assert (cfg.remove_root, cfg.lr_schedule) == (False, "constant")
    path.write_text(yaml.safe_dump({"method": "scanimate", "scanimate": dataclasses.asdict(ScanimateConfig()),
                                    "subjects": []}))
    cfg, _ = load_scanimate_config(path)
    assert (cfg.remove_root, cfg.lr_schedule) == (True, "published")


def _published_rates(n_skin: int, n_cycle: int, n_sdf: int) -> tuple[list, list, list]:
    """The learning rate (and cycle weight) at each epoch of each phase, by replaying the published training
    loop's in-place updates: one skinning rate carried into the cycle phase, its own SDF rate."""
    lr, cycle, skin, cyc, sdf = 1.0, 1.0, [], [], []
    for epoch in range(n_skin):
        if epoch == n_skin // 2 or epoch == 3 * (n_skin // 4):
            lr *= 0.1
        skin.append((lr, 1.0))
    for epoch in range(n_cycle):
        if epoch == n_cycle // 2 or epoch == 3 * (n_cycle // 4):
            cycle *= 10.0
            lr *= 0.1
        cyc.append((lr, cycle))
    lr = 1.0
    for epoch in range(n_sdf):
        if epoch == n_sdf // 4:
            lr *= 0.5
        if epoch == n_sdf // 2 or epoch == 3 * (n_sdf // 4):
            lr *= 0.1
        sdf.append((lr, 1.0))
    return skin, cyc, sdf


@pytest.mark.parametrize("epochs", [(40, 40, 40), (100, 500, 4000), (2, 2, 6), (1, 3, 1), (7, 5, 9)])
def test_published_schedule_replays_the_training_script(epochs):
    from fite.template.scanimate import PHASES, schedule_factors

    for phase, expected in zip(PHASES, _published_rates(*epochs), strict=True):
        got = [schedule_factors(phase, e, epochs, "published") for e in range(len(expected))]
        np.testing.assert_allclose(got, expected, rtol=1e-12)
        assert schedule_factors(phase, 3, epochs, "constant") == (1.0, 1.0)


def test_training_sets_the_scheduled_rate_each_step(scanimate_subject):
    """The optimiser's rate and the logged rate follow the schedule step by step (2 steps per epoch)."""
    from fite.data import NEEDS, Subject
    from fite.template.scanimate import schedule_factors, scanimate_frames
    from fite.template.scanimate_run import _start, tiny

    import dataclasses

    subject = Subject(scanimate_subject)
    body = subject.body
    cfg = dataclasses.replace(tiny(), lr_schedule="published")
    scans = list(subject.iter_frames("train", needs=NEEDS["template"]))[:2] * 2  # 4 frames, batch 2
    frames = scanimate_frames(body, scans, body.canonical_pose(cfg.leg_angle_deg).double(), samples=300, seed=0)
    run = _start(body, frames, cfg, seed=0)
    assert run.steps_per_epoch == 2 and run.phase_steps == (4, 4, 12)
    epochs = (2, 2, 6)
    seen = []
    while run.step < run.total_steps:
        phase, epoch = run.phase, (run.step - {"skinning": 0, "cycle": 4, "sdf": 8}[run.phase]) // 2
        parts = run.step_once()
        opt = run.sdf_optimiser if phase == "sdf" else run.skin_optimiser
        want = cfg.lr * schedule_factors(phase, epoch, epochs, "published")[0]
        assert opt.param_groups[0]["lr"] == pytest.approx(want, rel=1e-12) and parts["lr"] == pytest.approx(want)
        seen.append(round(parts["lr"] / cfg.lr, 6))
    # two skinning epochs decay at epoch 0 (3·⌊2/4⌋ = 0) and 1 (⌊2/2⌋), as the published loop does
    assert seen == [0.1, 0.1, 0.01, 0.01, 0.001, 0.001, 0.0001, 0.0001] + [1.0, 1.0, 0.5, 0.5, 0.5, 0.5] + [0.05] * 6


def test_scanimate_run_trains_checkpoints_resumes_exactly_and_reports(scanimate_subject, tmp_path):
    run = tmp_path / "runs" / "scanimate"
    args = ["train", str(run), "--subjects", str(scanimate_subject), "--method", "scanimate", "--preset", "tiny",
            "--set", "checkpoint_every=4", "--no-progress", "--threads", "1"]
    assert main(args) == 0
    cfg = yaml.safe_load((run / "config.yaml").read_text())
    assert cfg["method"] == "scanimate" and cfg["scanimate"]["sdf_epochs"] == 6 and cfg["preset"] == "tiny"
    out = run / "scanimate" / "tights"
    # 3 frames, batch 2: one step per epoch, 2 + 2 + 6 steps
    report = json.loads((run / "report" / "train.json").read_text())["tights"]
    assert report["phase_steps"] == [2, 2, 6] and report["steps"] == 10
    ckpts = sorted((out / "checkpoints").glob("step-*.pt"))
    assert [c.name for c in ckpts] == ["step-000000004.pt", "step-000000008.pt", "step-000000010.pt"]
    for name in ("canonical.png", "loss.png", "diagnostics.json"):
        assert (out / name).is_file()
    diag = json.loads((out / "diagnostics.json").read_text())
    assert np.isfinite(diag["cycle_point_mean_mm"]) and diag["cycle_weights_l1"] >= 0
    phases = [json.loads(x)["phase"] for x in (out / "log.jsonl").read_text().splitlines()]
    assert phases == ["skinning", "cycle", "sdf", "sdf", "sdf"]  # steps 2, 4, 6, 8 and 10
    full = torch.load(ckpts[-1], weights_only=True)
    ckpts[-1].unlink()
    assert main(["train", str(run), "--resume", "--no-progress", "--threads", "1"]) == 0  # its own method
    again = torch.load(ckpts[-1], weights_only=True)
    for k in full["model"]:
        torch.testing.assert_close(again["model"][k], full["model"][k], rtol=0, atol=0)
    assert main(args) == 2  # checkpoints there: --resume or --fresh


def test_scanimate_settings_are_checked_before_any_work(scanimate_subject, tmp_path, capsys):
    run = tmp_path / "runs" / "bad"
    assert main(["train", str(run), "--subjects", str(scanimate_subject), "--method", "scanimate", "--set",
                 "scanimate.sdf_skip=9"]) == 2
    assert "scanimate.sdf_skip 9" in capsys.readouterr().err
    assert not run.exists()
    assert main(["train", str(run), "--method", "scanimate", "--preset", "paper", "--print-config"]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)["scanimate"]
    assert (printed["skin_epochs"], printed["cycle_epochs"], printed["sdf_epochs"]) == (100, 500, 4000)
    assert printed["lr"] == 4e-3 and printed["batch_size"] == 2 and printed["sdf_width"] == 512


def test_scanimate_run_is_evaluated_and_animated(tmp_path):
    """``fite evaluate`` gives a SCANimate row beside the base (the posed body); ``fite.load_run`` animates it."""
    import fite
    from fite.testing import write_closed_subject

    subject = write_closed_subject(tmp_path / "data" / "tights", tiny_body())
    run = tmp_path / "runs" / "scanimate"
    assert main(["train", str(run), "--subjects", str(subject), "--method", "scanimate", "--preset", "tiny",
                 "--set", "output_points=500", "--no-progress", "--threads", "1"]) == 0
    assert main(["evaluate", str(run), "--split", "test", "--frames", "1", "--poisson-depth", "6", "--samples",
                 "3000", "--minimal-body", "--no-progress"]) == 0
    res = json.loads((run / "report" / "metrics_test.json").read_text())["subjects"]["tights"]
    assert res["num_frames"] == 1 and np.isfinite(res["mean_chamfer_x1e5"])
    assert res["mean_base_chamfer_x1e5"] < 5  # the base is the posed body, and these scans are the body
    assert "scanimate (avatar)" in (run / "report" / "metrics_test.md").read_text()
    r = fite.load_run(run)
    assert r.method == "scanimate"
    anim = r.animate("tights", frames=1)
    assert anim.points.shape == (1, 500, 3) and np.isfinite(anim.points).all()


@pytest.mark.slow
def test_scanimate_learns_the_tiny_body(tmp_path):
    """50 + 50 + 300 epochs on 4 frames of the tiny body (2 steps per epoch: 800 steps): the trained
    skinning closes the cycle on the scan to millimetres, and the posed zero level set lies on the scan
    and covers it (RMS distances both ways). Measured: cycle 4.9 mm mean (p95 21 mm), surface to scan
    12.6-13.2 mm, scan to surface 8.5-9.5 mm."""
    import dataclasses

    from fite.data import Subject
    from fite.template.scanimate_run import tiny, train_scanimate_subject

    subject = Subject(write_template_subject(tmp_path / "data" / "tights", tiny_body(), frames=4))
    # tiny's constant rate: 100 skinning steps decayed from the half on (the published schedule) leave
    # the cycle at 33 mm; this test is of the losses and networks, the schedule has its own test above
    cfg = dataclasses.replace(tiny(), skin_epochs=50, cycle_epochs=50, sdf_epochs=300, checkpoint_every=10_000,
                              log_every=100)
    torch.set_num_threads(1)
    report = train_scanimate_subject(subject, cfg, tmp_path / "out", progress=False)
    d = report["diagnostics"]
    assert d["cycle_point_mean_mm"] < 15, d
    surface = [s["surface_to_scan_rms_mm"] for s in d["surface"]]
    cover = [s["scan_to_surface_rms_mm"] for s in d["surface"]]
    assert len(surface) == 3 and max(surface) < 25 and max(cover) < 20, d
