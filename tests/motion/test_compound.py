"""Compound motions: parts joined by '+' play in order with blended poses between them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation, Slerp

from fite.cli import main
from fite.errors import ConfigError, DataError
from fite.motion.procedural import procedural_motion
from fite.motion.resolve import concatenate_motions, motion_label, motion_parts, resolve_motion
from fite.motion.sequence import MotionSequence


def test_parts_and_labels(tmp_path):
    assert motion_parts("walk") == ["walk"]
    assert motion_parts("walk + squat:2") == ["walk", "squat:2"]
    odd = tmp_path / "a+b.bvh"
    odd.write_text("HIERARCHY")
    assert motion_parts(str(odd)) == [str(odd)]  # an existing file keeps its '+'
    assert motion_label("walk+range-of-motion:22.5+/data/cmu_131_01.bvh") == "walk+range-of-motion+cmu_131_01"
    with pytest.raises(ConfigError, match="empty part"):
        motion_parts("walk++squat")


def test_compound_resolves_each_part_with_its_seconds(smpl_like):
    seq = resolve_motion("walk:1+squat", smpl_like, fps=30.0, seconds=0.5)
    walk = procedural_motion("walk", smpl_like, seconds=1.0, fps=30.0)
    squat = procedural_motion("squat", smpl_like, seconds=0.5, fps=30.0)
    assert seq.num_frames == 30 + 15 + 15 and seq.fps == 30.0 and seq.name == "walk+squat"
    torch.testing.assert_close(seq.poses[:30], walk.poses)
    torch.testing.assert_close(seq.poses[45:], squat.poses)
    torch.testing.assert_close(seq.transl[45:], squat.transl)
    seq.check_body(smpl_like)


@pytest.mark.parametrize("bad, match", [("walk:abc", "NAME:SECONDS"), ("walk:-1", "positive"),
                                        ("walk+moonwalk", "procedural name"), ("walk+/none.bvh", "not found")])
def test_bad_parts(smpl_like, bad, match):
    with pytest.raises((ConfigError, DataError), match=match):
        resolve_motion(bad, smpl_like)


def test_transition_is_the_eased_geodesic(smpl_like):
    """Between two parts every joint turns along the slerp of its last and first rotation (scipy's
    Slerp as the reference), eased by smoothstep; the root translation moves the same way."""
    rng = np.random.default_rng(0)
    J = smpl_like.num_joints
    names, h = tuple(smpl_like.joint_names), smpl_like.hash

    def seq(T):
        poses = torch.from_numpy(Rotation.random(T * J, random_state=rng).as_rotvec().reshape(T, J, 3))
        return MotionSequence(poses, torch.from_numpy(rng.normal(size=(T, 3))), 30.0, names, h, "r")

    a, b = seq(3), seq(4)
    n = 9
    out = concatenate_motions([a, b], transition_frames=n)
    assert out.num_frames == 3 + n + 4
    t = np.arange(1, n + 1) / (n + 1)
    s = t * t * (3 - 2 * t)
    for j in range(J):  # reference per joint; the code under test is batched
        key = Rotation.from_rotvec(np.stack([a.poses[-1, j].numpy(), b.poses[0, j].numpy()]))
        want = Slerp([0.0, 1.0], key)(s)
        got = Rotation.from_rotvec(out.poses[3:3 + n, j].numpy())
        assert np.all((want.inv() * got).magnitude() < 1e-9)
    want_x = a.transl[-1].numpy() + s[:, None] * (b.transl[0] - a.transl[-1]).numpy()
    np.testing.assert_allclose(out.transl[3:3 + n].numpy(), want_x, atol=1e-12)
    # no frame-to-frame jump larger than the eased geodesic's steepest step
    R = Rotation.from_rotvec(out.poses[2:3 + n + 1].reshape(-1, 3).numpy())
    steps = (R[:-J].inv() * R[J:]).magnitude().reshape(n + 1, J)
    total = (Rotation.from_rotvec(a.poses[-1].numpy()).inv() * Rotation.from_rotvec(b.poses[0].numpy())).magnitude()
    assert np.all(steps <= 1.5 * total[None] / (n + 1) + 1e-9)


def test_refuses_mixed_bodies_or_rates(smpl_like, tiny):
    a = procedural_motion("walk", smpl_like, seconds=0.2)
    with pytest.raises(DataError, match="same body"):
        concatenate_motions([a, procedural_motion("walk", tiny, seconds=0.2)])
    with pytest.raises(DataError, match="frame rate"):
        concatenate_motions([a, procedural_motion("walk", smpl_like, seconds=0.2, fps=25.0)])


def test_cli_writes_a_compound_motion(tmp_path, smpl_like, capsys):
    body = tmp_path / "body.npz"
    smpl_like.save(body)
    out = tmp_path / "m.npz"
    assert main(["motion", "walk:1+squat:0.5", "--body", str(body), "--out", str(out)]) == 0
    seq = MotionSequence.load(out, body=smpl_like)
    assert seq.num_frames == 60 and "2 parts" in capsys.readouterr().out
    assert main(["motion", "walk+squat", "--frames", "0:10", "--body", str(body), "--out", str(out)]) == 2
    assert "single BVH file" in capsys.readouterr().err
