"""Garments: embedded outfits, .mhclo parsing and fitting, skirt detection."""

from __future__ import annotations

import dataclasses

import igl
import numpy as np
import pytest

from fite.errors import ConfigError, DataError
from fite.synth import (
    EMBEDDED_OUTFITS,
    embedded_outfit,
    make_outfit,
    mhclo_garment,
    read_mhclo,
)
from fite.synth.garments import KNEE_COVER_M, body_levels

SUM_TOL = 1e-9  # float64 weight rows
GARMENTS = ("female_casualsuit02", "female_elegantsuit01", "female_sportsuit01", "male_casualsuit05")


def _body(build):
    return build.body.vertices.numpy(), build.body.faces.numpy()


@pytest.fixture(scope="module")
def outfits(anny_build):
    return {n: embedded_outfit(n, anny_build) for n in EMBEDDED_OUTFITS}


def test_embedded_outfits_build(outfits, anny_build):
    J = anny_build.body.num_joints
    for name, o in outfits.items():
        assert len(o.garments) == (1 if name == "tights" else 2)
        assert o.hidden_body_vertices.dtype == np.int64 and len(o.hidden_body_vertices) > 1000
        for g in o.garments:
            assert g.vertices.shape[1] == 3 and g.faces.dtype == np.int64 and g.weights.shape == (g.num_vertices, J)
            assert np.abs(g.weights.sum(1) - 1).max() < SUM_TOL
            assert ((g.hang >= 0) & (g.hang <= 1)).all()
    assert outfits["tights"].garments[0].num_vertices == 2674  # the whole helper-tights layer


def test_tights_pushed_out(outfits, anny_build):
    v, f = _body(anny_build)
    s = igl.signed_distance(outfits["tights"].garments[0].vertices, v, f)[0]
    assert s.min() > 0
    assert np.mean(s >= 0.010 - 1e-4) >= 0.99  # a few vertices bridge the buttock cleft


def test_skirt_lengths(outfits, anny_build):
    lv = body_levels(anny_build)
    skirt = outfits["skirt"].garments[1].vertices
    dress = outfits["long-dress"].garments[1].vertices
    assert abs(skirt[:, 1].min() - (lv.knee_y - KNEE_COVER_M)) < 0.02  # knee length: covers the knee
    assert abs(dress[:, 1].min() - lv.ankle_y) < 0.1
    assert outfits["skirt"].garments[1].hang.max() == pytest.approx(1.0)


def test_unknown_outfit(anny_build):
    with pytest.raises(ConfigError, match="unknown"):
        make_outfit("cape", anny_build)


@pytest.mark.parametrize("name", GARMENTS)
def test_mhclo_files_fit(shared_data, anny_build, name):
    path = shared_data / "makehuman" / "clothes" / name / f"{name}.mhclo"
    b = read_mhclo(path)
    assert b.refs.shape[1] == 3 and len(b.delete_verts) > 100
    g, hidden = mhclo_garment(path, anny_build)
    v, _ = _body(anny_build)
    assert (g.vertices.min(0) > v.min(0) - 0.15).all() and (g.vertices.max(0) < v.max(0) + 0.15).all()
    assert np.abs(g.weights.sum(1) - 1).max() < SUM_TOL
    assert hidden.max() < len(v)
    assert (g.hang > 0).any() == (name == "female_elegantsuit01")  # only the elegant suit has a skirt


def _write_synthetic(tmp_path, lines, obj_v):
    obj = tmp_path / "g.obj"
    obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in obj_v) + "f 1 2 3\nf 1 3 4\n")
    p = tmp_path / "g.mhclo"
    p.write_text("name synthetic\nobj_file g.obj\nx_scale 5399 11998 1.3980\n"
                 "y_scale 791 881 2.2048\nz_scale 962 5320 1.8461\nverts 0\n" + "\n".join(lines)
                 + "\ndelete_verts\n100 - 104 200\n")
    return p


def test_synthetic_single_and_body_references(tmp_path, anny_build):
    mv = anny_build.makehuman.vertices.numpy()
    mw = anny_build.makehuman.weights.numpy()
    b2m = anny_build.body_to_makehuman.numpy()
    ids = [int(b2m[k]) for k in (10, 500, 1000)]  # body (non-helper) hm08 vertices
    lines = [str(ids[0]), str(ids[1]), f"{ids[0]} {ids[1]} {ids[2]} 0.2 0.3 0.5 0 0 0",
             f"{ids[2]} {ids[2]} {ids[2]} 1 0 0 0.1 -0.2 0.3"]
    p = _write_synthetic(tmp_path, lines, np.zeros((4, 3)))
    b = read_mhclo(p)
    assert b.delete_verts.tolist() == [100, 101, 102, 103, 104, 200]
    g, hidden = mhclo_garment(p, anny_build)
    np.testing.assert_allclose(g.vertices[0], mv[ids[0]], atol=1e-12)  # exactly on the base vertex
    np.testing.assert_allclose(g.vertices[1], mv[ids[1]], atol=1e-12)
    np.testing.assert_allclose(g.vertices[2], 0.2 * mv[ids[0]] + 0.3 * mv[ids[1]] + 0.5 * mv[ids[2]], atol=1e-12)
    dm = mv * 10  # offsets are scaled per axis in decimetres: |v_i − v_j|_axis / s
    scale = np.array([abs(dm[5399, 0] - dm[11998, 0]) / 1.3980, abs(dm[791, 1] - dm[881, 1]) / 2.2048,
                      abs(dm[962, 2] - dm[5320, 2]) / 1.8461])
    np.testing.assert_allclose(g.vertices[3], mv[ids[2]] + 0.1 * np.array([0.1, -0.2, 0.3]) * scale, atol=1e-12)
    np.testing.assert_allclose(g.weights[2], 0.2 * mw[ids[0]] + 0.3 * mw[ids[1]] + 0.5 * mw[ids[2]], atol=1e-12)
    assert set(b2m[hidden].tolist()) <= {100, 101, 102, 103, 104, 200}


@pytest.mark.parametrize("bad, match", [("1 2 3 0.5 0.5", "expected 1"), ("1 2 x 0.1 0.2 0.7 0 0 0", "non-numeric")])
def test_malformed_lines(tmp_path, bad, match):
    p = _write_synthetic(tmp_path, ["1", bad, "2", "3"], np.zeros((4, 3)))
    with pytest.raises(DataError, match=r"g\.mhclo:8"):
        read_mhclo(p)
    with pytest.raises(DataError, match=match):
        read_mhclo(p)


def test_gap_segments_follow_the_hem(outfits, anny_build):
    from fite.synth.generate import gap_segments

    body = anny_build.body
    assert gap_segments(body, outfits["tights"]) == ()  # nothing hangs
    assert gap_segments(body, outfits["skirt"]) == ("knees", "thighs")  # knee length covers the knees
    assert gap_segments(body, outfits["long-dress"]) == ("knees", "thighs")
    short = outfits["skirt"].garments[1]
    hem = short.vertices.copy()
    lv = body_levels(anny_build)
    hem[:, 1] = np.maximum(hem[:, 1], lv.knee_y + 0.08)  # a mini skirt: hem well above the knees
    mini = dataclasses.replace(outfits["skirt"], garments=(outfits["skirt"].garments[0],
                                                           dataclasses.replace(short, vertices=hem)))
    assert gap_segments(body, mini) == ("thighs",)
