"""Bad input against the ``fite`` CLI: every case must end in a one-line error (or a clean run) and lose
no file of the user's.

Each case writes its inputs into its own folder, puts the user's own files (``mine*``) where a careless
``--fresh``/``--overwrite`` would delete them, runs ``fite.cli.main`` in this process and records the
exit code, whether stderr ends in the one-line error (``fite: error: …``, or argparse's ``fite X: error:``),
whether anything looked like a traceback (a Python traceback, or ``internal error``, exit 1) and whether
any ``mine*`` file was lost or changed. ``python benchmarks/bad_inputs.py [--only GROUP,...] [--md FILE]``
prints the table grouped by loader.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import pickle
import shutil
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _common import SHARED_DATA, add_data_argument  # noqa: E402

SHARED_BVH = Path("mocap") / "cmu_01_01.bvh"
"""The CMU file whose first frames the BVH cases mutate, inside the shared data folder."""

def _test_config(section: str) -> str:
    """The tests' small settings of ``section`` as a ``--config`` file (the presets are minutes long)."""
    from fite import testing

    return testing.config_file(section)



@dataclass
class Case:
    group: str
    name: str
    setup: Callable[[Path, Fixtures], list[str]]
    """Writes the case's inputs into its folder and returns the argv after ``fite``."""
    expect: str = "error"
    """``error`` (exit 2 with a one-line error) or ``ok`` (exit 0; e.g. a warning is enough)."""


@dataclass
class Result:
    case: Case
    code: int
    last_line: str
    one_line: bool
    traceback: bool
    lost: list[str]
    seconds: float

    @property
    def passed(self) -> bool:
        wanted = (self.code == 2 and self.one_line) if self.case.expect == "error" else self.code == 0
        return wanted and not self.traceback and not self.lost


# ------------------------------------------------------------------------------------------- fixtures
class Fixtures:
    """Valid inputs the cases mutate: a body, two subjects, a trained tiny run, a BVH, a scan folder."""

    def __init__(self, root: Path, data: Path = SHARED_DATA) -> None:
        from fite.testing import smpl_like_body

        self.root = root
        self.body = smpl_like_body()
        self.body_path = root / "body.npz"
        self.body.save(self.body_path)
        self.subjects = [self._subject(root / "data" / name, seed) for name, seed in (("a", 1), ("b", 2))]
        self.run = root / "run"
        self._cli(["train", str(self.run), "--subjects", *map(str, self.subjects), "--config", _test_config("avatar"),
                   "--stand-in", "--epochs", "1", "--no-progress", "--threads", "1"])
        self.bvh_text = _small_bvh(data / SHARED_BVH)
        self.scans = self._scans(root / "scans")

    def _cli(self, argv: list[str]) -> None:
        from fite import cli

        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
            code = cli.main(argv)
        if code != 0:
            raise RuntimeError(f"fixture command fite {' '.join(argv)} failed: {err.getvalue()[-2000:]}")

    def _subject(self, root: Path, seed: int) -> Path:
        from fite.testing import write_point_subject

        return write_point_subject(root, self.body, seed=seed)

    def _scans(self, root: Path) -> Path:
        import trimesh

        from fite.testing import random_pose

        root.mkdir(parents=True)
        rng = np.random.default_rng(3)
        for i in range(2):
            pose = random_pose(self.body.num_joints, scale=0.3, rng=rng)
            v = self.body.posed_vertices(pose).numpy()
            trimesh.Trimesh(v, self.body.faces.numpy(), process=False).export(root / f"frame{i}.ply")
            (root / f"frame{i}.json").write_text(json.dumps({"pose": pose.numpy().tolist(),
                                                             "transl": [0.0, 0.0, 0.0]}))
        return root

    def copy_subject(self, dest: Path, k: int = 0) -> Path:
        shutil.copytree(self.subjects[k], dest)
        return dest

    def copy_run(self, dest: Path) -> Path:
        shutil.copytree(self.run, dest)
        return dest


def _small_bvh(path: Path) -> str:
    """The first 20 frames of the CMU file ``path``, or (without it) a small hand-made MotionBuilder-named skeleton."""
    if path.is_file():
        text = path.read_text()
        head, motion = text.split("MOTION", 1)
        lines = motion.strip().splitlines()
        return head + "MOTION\nFrames: 20\n" + lines[1] + "\n" + "\n".join(lines[2:22]) + "\n"
    joints = [("Hips", None, (0, 0, 0)), ("LeftUpLeg", "Hips", (1.6, -0.5, 0)), ("LeftLeg", "LeftUpLeg", (0, -7, 0)),
              ("LeftFoot", "LeftLeg", (0, -7, 0)), ("RightUpLeg", "Hips", (-1.6, -0.5, 0)),
              ("RightLeg", "RightUpLeg", (0, -7, 0)), ("RightFoot", "RightLeg", (0, -7, 0)),
              ("Spine", "Hips", (0, 2, 0)), ("Neck", "Spine", (0, 8, 0)), ("Head", "Neck", (0, 2, 0))]
    children: dict = {}
    for name, parent, _ in joints:
        children.setdefault(parent, []).append(name)
    offsets = {n: o for n, _, o in joints}

    def block(name: str, depth: int) -> list[str]:
        pad = "  " * depth
        kind = "ROOT" if depth == 0 else "JOINT"
        chan = ("CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if depth == 0
                else "CHANNELS 3 Zrotation Yrotation Xrotation")
        out = [f"{pad}{kind} {name}", f"{pad}{{", f"{pad}  OFFSET {' '.join(map(str, offsets[name]))}", f"{pad}  {chan}"]
        kids = children.get(name, [])
        for c in kids:
            out += block(c, depth + 1)
        if not kids:
            out += [f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 -1 0", f"{pad}  }}"]
        return out + [f"{pad}}}"]

    rows = ["0 17 0 " + " ".join(["0"] * (3 * len(joints)))] * 20
    return "HIERARCHY\n" + "\n".join(block("Hips", 0)) + "\nMOTION\nFrames: 20\nFrame Time: 0.033333\n" + "\n".join(rows) + "\n"


# --------------------------------------------------------------------------------------------- cases
def _mine(folder: Path, name: str = "mine.txt", text: str = "the user's") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)


def _bvh(mutate: Callable[[str], str]) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        (d / "m.bvh").write_text(mutate(fx.bvh_text), encoding="utf-8")
        return ["motion", str(d / "m.bvh"), "--body", str(fx.body_path), "--out", str(d / "out.npz")]
    return setup


def _replace_line(prefix: str, new: str) -> Callable[[str], str]:
    def f(text: str) -> str:
        return "\n".join(new if ln.strip().startswith(prefix) else ln for ln in text.splitlines()) + "\n"
    return f


def _drop_joints(names: tuple[str, ...]) -> Callable[[str], str]:
    """Rename the joints so no naming variant knows them (the leg then has no source)."""
    def f(text: str) -> str:
        for k, n in enumerate(names):
            text = text.replace(f"JOINT {n}\n", f"JOINT Unknown{k}\n")
        return text
    return f


def _motion_rows(fn: Callable[[list[str]], list[str]]) -> Callable[[str], str]:
    def f(text: str) -> str:
        head, motion = text.split("MOTION", 1)
        lines = motion.strip().splitlines()
        return head + "MOTION\n" + "\n".join(lines[:2] + fn(lines[2:])) + "\n"
    return f


def _first_value(value: str) -> Callable[[list[str]], list[str]]:
    return lambda rows: [" ".join([value, *rows[0].split()[1:]]), *rows[1:]]


def _frame_case(arrays: Callable[[Fixtures], dict] | None = None, *, raw: bytes | None = None,
                command: str = "check", npy: bool = False) -> Callable[[Path, Fixtures], list[str]]:
    """A subject whose first training frame is replaced by ``arrays`` (or ``raw`` bytes)."""
    def setup(d: Path, fx: Fixtures) -> list[str]:
        s = fx.copy_subject(d / "s")
        target = s / "train" / "0000.npz"
        if raw is not None:
            target.write_bytes(raw)
        elif npy:
            with open(target, "wb") as f:
                np.save(f, np.zeros((4, 3)))
        else:
            with open(target, "wb") as f:
                np.savez(f, **arrays(fx))
        _mine(s / "train", "mine.txt")
        if command == "check":
            return ["check", str(s), "--needs", "avatar"]
        return ["train", str(d / "r"), "--subjects", str(s), "--config", _test_config("avatar"), "--stand-in", "--epochs", "1",
                "--no-progress"]
    return setup


def _valid_frame(fx: Fixtures, **changes) -> dict:
    from fite._util.io import load_npz

    z = load_npz(fx.subjects[0] / "train" / "0000.npz")
    z.update(changes)
    return {k: v for k, v in z.items() if v is not None}


def _body_case(change: Callable[[dict], dict] | None = None, *, raw: bytes | None = None
               ) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        from fite._util.io import load_npz

        s = fx.copy_subject(d / "s")
        if raw is not None:
            (s / "body.npz").write_bytes(raw)
        else:
            z = change(load_npz(fx.body_path))
            with open(s / "body.npz", "wb") as f:
                np.savez(f, **z)
        return ["check", str(s)]
    return setup


def _with(z: dict, **kw) -> dict:
    out = dict(z)
    for k, v in kw.items():
        if v is None:
            out.pop(k, None)
        else:
            out[k] = v(out) if callable(v) else v
    return out


def _motion_npz(make: Callable[[Fixtures], dict] | None = None, *, raw: bytes | None = None
                ) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        path = d / "m.npz"
        if raw is not None:
            path.write_bytes(raw)
        else:
            with open(path, "wb") as f:
                np.savez(f, **make(fx))
        return ["animate", str(fx.run), "--subject", "a", "--motion", str(path), "--out", str(d / "anim"),
                "--no-gif", "--no-progress"]
    return setup


def _valid_motion(fx: Fixtures, **kw) -> dict:
    J = fx.body.num_joints
    z = {"poses": np.zeros((3, J, 3), np.float32), "transl": np.zeros((3, 3), np.float32),
         "fps": np.array(30.0), "joint_names": np.array(fx.body.joint_names),
         "body_hash": np.array(fx.body.hash)}
    return _with(z, **kw)


def _mhclo(text: Callable[[str], str], *, obj: str | None = None) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        (d / "g.obj").write_text(obj if obj is not None else "v 0 1 0\nv 0.1 1 0\nv 0 1.1 0\nf 1 2 3\n")
        base = "name g\nobj_file g.obj\nx_scale 5399 11998 1.4\ny_scale 791 881 2.0\nz_scale 962 5320 1.3\nverts 0\n"
        rows = "\n".join(["100 200 300 0.3 0.3 0.4 0 0 0"] * 3)
        (d / "g.mhclo").write_text(text(base + rows + "\n"))
        return ["synth", "--out", str(d / "s"), "--outfit", str(d / "g.mhclo"), "--frames", "1", "--workers", "1",
                "--procedural", "walk", "--seconds", "0.2", "--no-progress", "--poisson-depth", "5"]
    return setup


def _scan_case(mutate: Callable[[Path, Fixtures], None], *, extra: tuple[str, ...] = ()
               ) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        src = d / "scans"
        shutil.copytree(fx.scans, src)
        mutate(src, fx)
        return ["import", "scans", str(src), "--body", str(fx.body_path), "--out", str(d / "out"),
                "--num-points", "200", "--no-progress", *extra]
    return setup


def _raw_case(write: Callable[[Path], None], *, extra: tuple[str, ...] = ()
              ) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        src = d / "raw"
        src.mkdir()
        write(src)
        return ["import", "scans", str(src), "--fit-body", "--out", str(d / "out"), "--no-progress", *extra]
    return setup


def _cloud(path: Path, points: np.ndarray) -> None:
    import trimesh

    trimesh.PointCloud(points).export(path)


def _column(height: float, n: int = 400) -> np.ndarray:
    """Points of an upright column ``height`` units tall: a scan's size without its shape."""
    rng = np.random.default_rng(0)
    p = rng.uniform(-0.2, 0.2, (n, 3))
    p[:, 1] = rng.uniform(0.0, height, n)
    return p


def _yaml(text: str | None) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        path = d / "c.yaml"
        if text is not None:
            path.write_text(text)
        return ["train", str(d / "r"), "--subjects", *map(str, fx.subjects), "--preset", "tiny", "--stand-in",
                "--config", str(path), "--no-progress"]
    return setup


def _train_set(*items: str) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        sets = [x for item in items for x in ("--set", item)]
        return ["train", str(d / "r"), "--subjects", *map(str, fx.subjects), "--config", _test_config("avatar"), "--stand-in",
                "--epochs", "1", "--no-progress", *sets]
    return setup


def _checkpoint(write: Callable[[Path], None]) -> Callable[[Path, Fixtures], list[str]]:
    def setup(d: Path, fx: Fixtures) -> list[str]:
        run = fx.copy_run(d / "run")
        ckpts = sorted((run / "checkpoints").glob("step-*.pt"))
        write(ckpts[-1])
        return ["animate", str(run), "--subject", "a", "--procedural" if False else "--frames", "2",
                "--out", str(d / "anim"), "--no-gif", "--no-progress"]
    return setup


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/fite-pwned",))


def _cases() -> list[Case]:
    C = Case
    cases: list[Case] = []
    add = cases.append
    # ---------------------------------------------------------------- BVH
    g = "BVH (fite motion)"
    add(C(g, "Frame Time: 0", _bvh(_replace_line("Frame Time", "Frame Time: 0"))))
    add(C(g, "Frame Time negative", _bvh(_replace_line("Frame Time", "Frame Time: -0.01"))))
    add(C(g, "Frame Time nan", _bvh(_replace_line("Frame Time", "Frame Time: nan"))))
    add(C(g, "Frames: 10^12", _bvh(_replace_line("Frames:", "Frames: 1000000000000"))))
    add(C(g, "Frames: -3", _bvh(_replace_line("Frames:", "Frames: -3"))))
    add(C(g, "Frames: non-ASCII digit", _bvh(_replace_line("Frames:", "Frames: ٣"))))
    add(C(g, "CHANNELS 10^9", _bvh(lambda t: t.replace("CHANNELS 3", "CHANNELS 999999999", 1))))
    add(C(g, "CHANNELS count without names", _bvh(lambda t: t.replace("CHANNELS 3 Zrotation Yrotation Xrotation",
                                                                         "CHANNELS 3", 1))))
    add(C(g, "all OFFSETs zero", _bvh(lambda t: "\n".join(
        ln.split("OFFSET")[0] + "OFFSET 0 0 0" if "OFFSET" in ln else ln for ln in t.splitlines()) + "\n")))
    add(C(g, "NaN channel value", _bvh(_motion_rows(_first_value("nan")))))
    add(C(g, "inf channel value", _bvh(_motion_rows(_first_value("inf")))))
    add(C(g, "non-number channel value", _bvh(_motion_rows(_first_value("abc")))))
    add(C(g, "rows shorter than the channels", _bvh(_motion_rows(lambda r: [" ".join(x.split()[:-2]) for x in r]))))
    add(C(g, "fewer rows than Frames", _bvh(_motion_rows(lambda r: r[:5]))))
    add(C(g, "no MOTION section", _bvh(lambda t: t.split("MOTION")[0])))
    add(C(g, "empty file", _bvh(lambda t: "")))
    add(C(g, "binary junk", _bvh(lambda t: "\x00\x01\x02\xff" * 100)))
    add(C(g, "unbalanced braces", _bvh(lambda t: t.replace("}", "", 3))))
    add(C(g, "no ROOT", _bvh(lambda t: t.replace("ROOT", "ROOTX", 1))))
    add(C(g, "left leg joints missing", _bvh(_drop_joints(("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase")))))
    add(C(g, "file missing", lambda d, fx: ["motion", str(d / "none.bvh"), "--body", str(fx.body_path),
                                            "--out", str(d / "o.npz")]))
    add(C(g, "a folder named .bvh", lambda d, fx: ((d / "x.bvh").mkdir(), ["motion", str(d / "x.bvh"), "--body",
                                                                           str(fx.body_path), "--out", str(d / "o.npz")])[1]))
    add(C(g, "--frames 5:2:0", lambda d, fx: (_bvh(lambda t: t)(d, fx) + ["--frames", "5:2:0"])))
    add(C(g, "--fps 0", lambda d, fx: (_bvh(lambda t: t)(d, fx) + ["--fps", "0"])))
    # ---------------------------------------------------------------- motion npz
    g = "motion npz (fite animate --motion)"
    add(C(g, "not a zip", _motion_npz(raw=b"hello")))
    add(C(g, ".npy renamed .npz", lambda d, fx: _npy_motion(d, fx)))
    add(C(g, "poses missing", _motion_npz(lambda fx: _valid_motion(fx, poses=None))))
    add(C(g, "poses wrong joint count", _motion_npz(lambda fx: _valid_motion(fx, poses=np.zeros((3, 5, 3)))))) 
    add(C(g, "poses NaN", _motion_npz(lambda fx: _valid_motion(fx, poses=np.full((3, fx.body.num_joints, 3), np.nan)))))
    add(C(g, "transl length differs", _motion_npz(lambda fx: _valid_motion(fx, transl=np.zeros((2, 3))))))
    add(C(g, "poses as strings", _motion_npz(lambda fx: _valid_motion(fx, poses=np.array(["a", "b"])))))
    add(C(g, "object array (pickle)", _motion_npz(raw=_npz_bytes(poses=np.array([{"a": 1}], dtype=object)))))
    add(C(g, "fps zero", _motion_npz(lambda fx: _valid_motion(fx, fps=np.array(0.0)))))
    add(C(g, "zip of text files", _motion_npz(raw=_zip_bytes({"poses.npy": b"not an array"}))))
    # ---------------------------------------------------------------- frame npz
    g = "frame npz (fite check / train)"
    add(C(g, "not a zip", _frame_case(raw=b"garbage")))
    add(C(g, "empty file", _frame_case(raw=b"")))
    add(C(g, ".npy renamed .npz", _frame_case(npy=True)))
    add(C(g, "zip of text files", _frame_case(raw=_zip_bytes({"pose.npy": b"xx"}))))
    add(C(g, "truncated npz", lambda d, fx: _truncated_frame(d, fx)))
    add(C(g, "object array (pickle)", _frame_case(raw=_npz_bytes(pose=np.array([{"a": 1}], dtype=object)))))
    add(C(g, "pose missing", _frame_case(lambda fx: _valid_frame(fx, pose=None))))
    add(C(g, "pose wrong joint count", _frame_case(lambda fx: _valid_frame(fx, pose=np.zeros((5, 3))))))
    add(C(g, "pose (N,) not divisible by 3", _frame_case(lambda fx: _valid_frame(fx, pose=np.zeros(10)))))
    add(C(g, "transl shape (2,)", _frame_case(lambda fx: _valid_frame(fx, transl=np.zeros(2)))))
    add(C(g, "pose as strings", _frame_case(lambda fx: _valid_frame(fx, pose=np.array(["x"] * 72)))))
    add(C(g, "scan_pc (N, 2)", _frame_case(lambda fx: _valid_frame(fx, scan_pc=np.zeros((600, 2), np.float32)))))
    add(C(g, "scan_n rows differ", _frame_case(lambda fx: _valid_frame(fx, scan_n=np.zeros((5, 3), np.float32)))))
    add(C(g, "NaN scan points (check)", _frame_case(lambda fx: _valid_frame(
        fx, scan_pc=_nan_rows(_valid_frame(fx)["scan_pc"])))))
    add(C(g, "NaN scan points (train)", _frame_case(lambda fx: _valid_frame(
        fx, scan_pc=_nan_rows(_valid_frame(fx)["scan_pc"])), command="train")))
    add(C(g, "pose wrong joint count (train)", _frame_case(lambda fx: _valid_frame(fx, pose=np.zeros((5, 3))),
                                                       command="train")))
    add(C(g, "inf transl (train)", _frame_case(lambda fx: _valid_frame(fx, transl=np.array([np.inf, 0, 0])),
                                               command="train")))
    add(C(g, "other point count (train)", _frame_case(lambda fx: _valid_frame(
        fx, scan_pc=_valid_frame(fx)["scan_pc"][:300], scan_n=_valid_frame(fx)["scan_n"][:300]), command="train"),
        expect="ok"))
    add(C(g, "no scan at all (train)", _frame_case(lambda fx: _valid_frame(fx, scan_pc=None, scan_n=None),
                                                   command="train")))
    add(C(g, "subject folder missing", lambda d, fx: ["check", str(d / "nowhere")]))
    # ---------------------------------------------------------------- body npz
    g = "body npz (fite check)"
    add(C(g, "not a zip", _body_case(raw=b"junk")))
    add(C(g, "empty", _body_case(raw=b"")))
    add(C(g, "missing weights", _body_case(lambda z: _with(z, weights=None))))
    add(C(g, "weights wrong shape", _body_case(lambda z: _with(z, weights=lambda o: o["weights"][:, :3]))))
    add(C(g, "NaN vertices", _body_case(lambda z: _with(z, vertices=lambda o: np.full_like(o["vertices"], np.nan)))))
    add(C(g, "faces out of range", _body_case(lambda z: _with(z, faces=lambda o: o["faces"] + 10**6))))
    add(C(g, "negative faces", _body_case(lambda z: _with(z, faces=lambda o: o["faces"] - 10**6))))
    add(C(g, "parents cycle", _body_case(lambda z: _with(z, parents=lambda o: np.roll(o["parents"], 1)))))
    add(C(g, "object array (pickle)", _body_case(raw=_npz_bytes(vertices=np.array([{"a": 1}], dtype=object)))))
    # ---------------------------------------------------------------- SMPL files
    g = "SMPL model (fite body --smpl)"
    add(C(g, "file missing", lambda d, fx: ["body", "--smpl", str(d / "none.pkl"), "--out", str(d / "b.npz")]))
    add(C(g, "pickle that runs code", lambda d, fx: _smpl(d, pickle.dumps(_Evil()))))
    add(C(g, "pickle of a list", lambda d, fx: _smpl(d, pickle.dumps([1, 2, 3]))))
    add(C(g, "pickle missing keys", lambda d, fx: _smpl(d, pickle.dumps({"v_template": np.zeros((3, 3))}))))
    add(C(g, "garbage .pkl", lambda d, fx: _smpl(d, b"\x80\x04garbage")))
    add(C(g, "npz missing keys", lambda d, fx: _smpl(d, _npz_bytes(v_template=np.zeros((3, 3))), ext=".npz")))
    add(C(g, "npz of wrong shapes", lambda d, fx: _smpl(d, _npz_bytes(
        v_template=np.zeros((3, 2)), f=np.zeros((1, 3), np.int64), weights=np.zeros((3, 24)),
        kintree_table=np.zeros((2, 24), np.int64), J_regressor=np.zeros((24, 3)), shapedirs=np.zeros((3, 3, 1)),
        posedirs=np.zeros((3, 3, 1))), ext=".npz")))
    add(C(g, "--betas not numbers", lambda d, fx: ["body", "--betas", "a,b", "--out", str(d / "b.npz")]))
    # ---------------------------------------------------------------- MakeHuman garments
    g = "MakeHuman .mhclo/.obj (fite synth --outfit)"
    add(C(g, "weights do not sum to 1", _mhclo(lambda t: t.replace("0.3 0.3 0.4", "0.9 0.9 0.9"))))
    add(C(g, "vertex index out of range", _mhclo(lambda t: t.replace("100 200 300", "100 200 99999999"))))
    add(C(g, "absurd vertex count in obj", _mhclo(lambda t: t, obj="v 0 1 0\n" * 3 + "f 1 2 99999999999\n")))
    add(C(g, "NaN offset", _mhclo(lambda t: t.replace("0.4 0 0 0", "0.4 nan 0 0"))))
    add(C(g, "missing obj", _mhclo(lambda t: t.replace("obj_file g.obj", "obj_file none.obj"))))
    add(C(g, "rows fewer than obj vertices", _mhclo(lambda t: t.rsplit("\n", 2)[0] + "\n")))
    add(C(g, "malformed row", _mhclo(lambda t: t.replace("100 200 300 0.3 0.3 0.4 0 0 0", "100 abc", 1))))
    add(C(g, "empty mhclo", _mhclo(lambda t: "")))
    add(C(g, "binary junk", _mhclo(lambda t: "\x00\xff" * 50)))
    add(C(g, "unknown outfit name", lambda d, fx: ["synth", "--out", str(d / "s"), "--outfit", "cape",
                                                   "--frames", "1", "--no-progress"]))
    # ---------------------------------------------------------------- scans
    g = "PLY/OBJ scans (fite import scans)"
    add(C(g, "garbage PLY", _scan_case(lambda s, fx: (s / "frame0.ply").write_bytes(b"ply\ngarbage"))))
    add(C(g, "empty PLY", _scan_case(lambda s, fx: (s / "frame0.ply").write_bytes(b""))))
    add(C(g, "NaN vertices", _scan_case(lambda s, fx: _nan_ply(s / "frame0.ply"))))
    add(C(g, "pose file with wrong joints", _scan_case(lambda s, fx: (s / "frame0.json").write_text(
        json.dumps({"pose": [[0, 0, 0]] * 5, "transl": [0, 0, 0]})))))
    add(C(g, "pose file a list", _scan_case(lambda s, fx: (s / "frame0.json").write_text("[1, 2]"))))
    add(C(g, "pose file not JSON", _scan_case(lambda s, fx: (s / "frame0.json").write_text("{pose"))))
    add(C(g, "pose file missing", _scan_case(lambda s, fx: (s / "frame0.json").unlink())))
    add(C(g, "pose with NaN", _scan_case(lambda s, fx: (s / "frame0.json").write_text(
        json.dumps({"pose": [[float("nan")] * 3] * fx.body.num_joints, "transl": [0, 0, 0]}).replace("NaN", "NaN")))))
    add(C(g, "open mesh without --close", _scan_case(lambda s, fx: _open_ply(s / "frame0.ply"))))
    add(C(g, "source folder empty", lambda d, fx: ((d / "empty").mkdir(), ["import", "scans", str(d / "empty"),
                                                                           "--body", str(fx.body_path), "--out",
                                                                           str(d / "o"), "--no-progress"])[1]))
    add(C(g, "--num-points 0", _scan_case(lambda s, fx: None, extra=("--num-points", "0"))))
    # ---------------------------------------------------------------- raw scans, body fitted
    g = "raw scans (fite import scans --fit-body)"
    add(C(g, "a 20-point cloud", _raw_case(lambda s: _cloud(s / "000.ply", np.random.default_rng(0).normal(size=(20, 3))))))
    add(C(g, "a 6 m tall scan", _raw_case(lambda s: _cloud(s / "000.ply", _column(6.0)))))
    add(C(g, "metres given for millimetres", _raw_case(lambda s: _cloud(s / "000.ply", 1000 * _column(1.7)),
                                                       extra=("--units", "m"))))
    add(C(g, "two objects in one OBJ", _raw_case(lambda s: (s / "000.obj").write_text(
        "o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\no b\nv 0 0 1\nv 1 0 1\nv 0 1 1\nf 4 5 6\n"))))
    add(C(g, "--body file missing", _raw_case(lambda s: _cloud(s / "000.ply", _column(1.7)),
                                              extra=("--body", "missing.pkl"))))
    add(C(g, "--gender 2", _raw_case(lambda s: _cloud(s / "000.ply", _column(1.7)), extra=("--gender", "2"))))
    add(C(g, "--height in cm", _raw_case(lambda s: _cloud(s / "000.ply", _column(1.7)), extra=("--height", "170"))))
    # ---------------------------------------------------------------- YAML configs
    g = "YAML config (fite train --config)"
    add(C(g, "file missing", _yaml(None)))
    add(C(g, "a list", _yaml("- a\n- b\n")))
    add(C(g, "not YAML", _yaml("epochs: [1\n")))
    add(C(g, "binary", _yaml("\x00\x01\x02")))
    add(C(g, "unknown key", _yaml("epoch: 3\n")))
    add(C(g, "float for an int", _yaml("epochs: 2.7\n")))
    add(C(g, "int for a bool", _yaml("predeform: 5\n")))
    add(C(g, "a scalar", _yaml("42\n")))
    # ---------------------------------------------------------------- --set
    g = "--set values"
    for item in ("epochs=2.7", "predeform=5", "batch_size=0", "lr=nan", "num_points=-1", "posmap_size=48",
                 "scan_points=-5", "nf=0", "checkpoint_every=0", "unknown=1", "novelty_low=5"):
        add(C(g, f"train --set {item}", _train_set(item)))
    add(C(g, "template --set steps=x", lambda d, fx: ["template", str(fx.copy_subject(d / "s")), "--config", _test_config("template"),
                                                      "--set", "steps=x", "--no-progress"]))
    add(C(g, "template --set unknown=1", lambda d, fx: ["template", str(fx.copy_subject(d / "s")), "--config",
                                                        _test_config("template"), "--set", "unknown=1", "--no-progress"]))
    add(C(g, "evaluate --set nf=8 (fixed by training)", lambda d, fx: ["evaluate", str(fx.run), "--set", "nf=8",
                                                                        "--no-progress"]))
    add(C(g, "animate --set novelty_high=1", lambda d, fx: ["animate", str(fx.run), "--subject", "a", "--set",
                                                            "novelty_high=1", "--no-progress"]))
    # ---------------------------------------------------------------- checkpoints
    g = "checkpoints (fite animate / train --resume)"
    add(C(g, "truncated", _checkpoint(lambda p: p.write_bytes(p.read_bytes()[:1000]))))
    add(C(g, "garbage", _checkpoint(lambda p: p.write_bytes(b"garbage"))))
    add(C(g, "pickle that runs code", _checkpoint(lambda p: p.write_bytes(pickle.dumps(_Evil())))))
    add(C(g, "a tensor, not a dict", _checkpoint(lambda p: _torch_save(p, "tensor"))))
    add(C(g, "other networks", _checkpoint(lambda p: _torch_save(p, "other"))))
    add(C(g, "resume --set nf=8", lambda d, fx: ["train", str(fx.copy_run(d / "run")), "--resume", "--set", "nf=8",
                                                 "--no-progress"]))
    add(C(g, "no checkpoints", lambda d, fx: (shutil.rmtree(fx.copy_run(d / "run") / "checkpoints"),
                                              ["animate", str(d / "run"), "--subject", "a", "--no-progress"])[1]))
    add(C(g, "config.yaml broken", lambda d, fx: ((fx.copy_run(d / "run") / "config.yaml").write_text("{"),
                                                  ["animate", str(d / "run"), "--subject", "a", "--no-progress"])[1]))
    # ---------------------------------------------------------------- output paths
    g = "output paths"
    add(C(g, "motion --out is a folder", lambda d, fx: ((d / "o.npz").mkdir(), ["motion", "--procedural", "walk",
                                                                                "--body", str(fx.body_path),
                                                                                "--out", str(d / "o.npz")])[1]))
    add(C(g, "motion --out under a file", lambda d, fx: ((d / "f").write_text("x"), ["motion", "--procedural", "walk",
                                                                                     "--body", str(fx.body_path),
                                                                                     "--out", str(d / "f" / "o.npz")])[1]))
    add(C(g, "body --out is a folder", lambda d, fx: ((d / "b.npz").mkdir(), ["body", "--out", str(d / "b.npz")])[1]))
    add(C(g, "synth --out is a file", lambda d, fx: ((d / "s").write_text("mine"), ["synth", "--out", str(d / "s"),
                                                                                    "--frames", "1", "--no-progress"])[1]))
    add(C(g, "demo --out is a file", lambda d, fx: ((d / "mine.txt").write_text("mine"),
                                                    ["demo", "--preset", "tiny", "--out", str(d / "mine.txt"),
                                                     "--no-progress"])[1]))
    add(C(g, "animate --out is a file", lambda d, fx: ((d / "mine.txt").write_text("mine"),
                                                       ["animate", str(fx.run), "--subject", "a", "--out",
                                                        str(d / "mine.txt"), "--no-gif", "--no-progress"])[1]))
    add(C(g, "render --out under a file", lambda d, fx: ((d / "mine.txt").write_text("mine"),
                                                         ["render", str(fx.body_path), "--out",
                                                          str(d / "mine.txt" / "x.png"), "--no-progress"])[1]))
    # ---------------------------------------------------------------- folders fite did not make
    g = "folders (--fresh / --overwrite / locks)"
    add(C(g, "synth --fresh on the user's folder", lambda d, fx: (_mine(d / "o" / "train", "mine.npz"),
                                                                  ["synth", "--out", str(d / "o"), "--fresh",
                                                                   "--frames", "1", "--no-progress"])[1]))
    add(C(g, "import --overwrite on the user's folder", lambda d, fx: (
        _mine(d / "o" / "train", "mine.npz"), _mine(d / "o" / "train", "mine-readme.txt"),
        ["import", "scans", str(fx.scans), "--body", str(fx.body_path), "--out", str(d / "o"), "--overwrite",
         "--num-points", "200", "--no-progress"])[2]))
    add(C(g, "demo --fresh on the user's folder", lambda d, fx: (_mine(d / "o"), _mine(d / "o" / "sub", "mine-data.txt"),
                                                                 ["demo", "--preset", "tiny", "--out", str(d / "o"),
                                                                  "--fresh", "--no-progress"])[2]))
    add(C(g, "train into the user's folder", lambda d, fx: (_mine(d / "o", "mine-log.jsonl"),
                                                            ["train", str(d / "o"), "--subjects", str(fx.subjects[0]),
                                                             "--config", _test_config("avatar"), "--stand-in", "--no-progress"])[1]))
    add(C(g, "import --overwrite keeps the user's files", lambda d, fx: _overwrite_after_import(d, fx), expect="ok"))
    add(C(g, "train while another process holds the run", lambda d, fx: _held_run(d, fx)))
    add(C(g, "template --fresh keeps the user's file", lambda d, fx: _template_fresh(d, fx), expect="ok"))
    return cases


def _npz_bytes(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _zip_bytes(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for k, v in members.items():
            z.writestr(k, v)
    return buf.getvalue()


def _nan_rows(pc: np.ndarray) -> np.ndarray:
    pc = pc.copy()
    pc[:5] = np.nan
    return pc


def _npy_motion(d: Path, fx: Fixtures) -> list[str]:
    with open(d / "m.npz", "wb") as f:
        np.save(f, np.zeros((3, fx.body.num_joints, 3)))
    return ["animate", str(fx.run), "--subject", "a", "--motion", str(d / "m.npz"), "--out", str(d / "anim"),
            "--no-gif", "--no-progress"]


def _truncated_frame(d: Path, fx: Fixtures) -> list[str]:
    s = fx.copy_subject(d / "s")
    p = s / "train" / "0000.npz"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return ["check", str(s)]


def _smpl(d: Path, data: bytes, ext: str = ".pkl") -> list[str]:
    (d / f"model{ext}").write_bytes(data)
    return ["body", "--smpl", str(d / f"model{ext}"), "--out", str(d / "b.npz")]


def _nan_ply(path: Path) -> None:
    import trimesh

    m = trimesh.load(path, process=False)
    v = np.asarray(m.vertices).copy()
    v[:3] = np.nan
    trimesh.Trimesh(v, m.faces, process=False).export(path)


def _open_ply(path: Path) -> None:
    import trimesh

    m = trimesh.load(path, process=False)
    trimesh.Trimesh(m.vertices, np.asarray(m.faces)[5:], process=False).export(path)


def _torch_save(path: Path, what: str) -> None:
    import torch

    if what == "tensor":
        torch.save(torch.zeros(3), path)
    else:
        blob = torch.load(path, weights_only=True)
        blob["model"] = {k: torch.zeros(v.shape[0] + 1, *v.shape[1:]) if v.ndim else v for k, v in blob["model"].items()}
        torch.save(blob, path)


def _overwrite_after_import(d: Path, fx: Fixtures) -> list[str]:
    from fite import cli

    argv = ["import", "scans", str(fx.scans), "--body", str(fx.body_path), "--out", str(d / "o"),
            "--num-points", "200", "--no-progress"]
    with contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(argv) == 0
    _mine(d / "o" / "train", "mine.npz")
    _mine(d / "o" / "train", "mine-readme.txt")
    return argv + ["--overwrite"]


def _held_run(d: Path, fx: Fixtures) -> list[str]:
    """A lock file naming a live process (this one's parent) on another host name: not stale."""
    run = fx.copy_run(d / "run")
    (run / ".fite-lock").write_text(json.dumps({"pid": os.getppid(), "host": "elsewhere"}))
    _mine(run)
    return ["train", str(run), "--resume", "--no-progress"]


def _template_fresh(d: Path, fx: Fixtures) -> list[str]:
    from fite.testing import tiny_body, write_template_subject

    s = write_template_subject(d / "s", tiny_body(), frames=2)
    argv = ["template", str(s), "--config", _test_config("template"), "--steps", "2", "--no-progress", "--threads", "1"]
    from fite import cli

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(argv) == 0
    _mine(s / "fite" / "template_run", "mine-notes.txt")
    _mine(s / "fite" / "template_run" / "checkpoints", "mine-best.pt")
    return argv + ["--fresh"]


# ----------------------------------------------------------------------------------------------- run
class _CurrentStderr(io.TextIOBase):
    """A stream that writes to whatever ``sys.stderr`` is now (logging binds its stream once)."""

    def write(self, s: str) -> int:
        return sys.stderr.write(s)


def run_case(case: Case, folder: Path, fx: Fixtures) -> Result:
    from fite import cli

    folder.mkdir(parents=True)
    argv = case.setup(folder, fx)
    mine = {p: p.read_bytes() for p in folder.rglob("mine*") if p.is_file()}
    err, out = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(argv)
        except SystemExit as e:  # argparse
            code = int(e.code or 0)
        except BaseException as e:  # noqa: BLE001 - anything escaping main is what this counts
            import traceback

            traceback.print_exc()
            code = -1
            if isinstance(e, KeyboardInterrupt):
                raise
    seconds = time.perf_counter() - t0
    text = err.getvalue()
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    last = lines[-1] if lines else ""
    one_line = last.startswith("fite: error: ") or (last.startswith("fite ") and ": error: " in last)
    if argv[0] == "check" and not lines:  # a report: one line per problem on stdout
        problems = [ln.strip()[2:] for ln in out.getvalue().splitlines() if ln.startswith("  - ")]
        last = f"fite check: {problems[0]}" if problems else ""
        one_line = bool(problems)  # one line per problem; a broken body also fails its frames
    traceback_seen = "Traceback (most recent call last)" in text or "internal error" in text or code in (1, -1)
    lost = [str(p.relative_to(folder)) for p, data in mine.items() if not p.is_file() or p.read_bytes() != data]
    return Result(case, code, last, one_line, traceback_seen, lost, seconds)


def run_all(work: Path, groups: set[str] | None = None, echo: Callable[[str], None] = print,
            data: Path = SHARED_DATA) -> list[Result]:
    if Path("/tmp/fite-pwned").exists():
        os.unlink("/tmp/fite-pwned")
    logging.basicConfig(level=logging.INFO, format="%(message)s", stream=_CurrentStderr())
    t0 = time.perf_counter()
    fx = Fixtures(work / "fixtures", data)
    echo(f"fixtures ready in {time.perf_counter() - t0:.1f} s")
    results = []
    cases = [c for c in _cases() if groups is None or any(g.lower() in c.group.lower() for g in groups)]
    for i, case in enumerate(cases):
        r = run_case(case, work / f"case{i:03d}", fx)
        results.append(r)
        echo(f"[{i + 1}/{len(cases)}] {'ok ' if r.passed else 'BAD'} {case.group} / {case.name}: exit {r.code}, "
             f"{r.last_line[:160]}")
    if Path("/tmp/fite-pwned").exists():
        raise SystemExit("a pickle ran code: /tmp/fite-pwned exists")
    return results


def markdown(results: list[Result]) -> str:
    lines = []
    groups: dict[str, list[Result]] = {}
    for r in results:
        groups.setdefault(r.case.group, []).append(r)
    tb = sum(r.traceback for r in results)
    lost = sum(len(r.lost) for r in results)
    lines.append(f"{len(results)} cases: {sum(r.passed for r in results)} as expected, {tb} tracebacks, "
                 f"{lost} user files lost.\n")
    for g, rs in groups.items():
        lines += [f"### {g} ({len(rs)})", "", "| case | exit | message | ok |", "|---|---:|---|---|"]
        for r in rs:
            msg = r.last_line.replace("|", "\\|")
            msg = msg if len(msg) <= 150 else msg[:147] + "..."
            lines.append(f"| {r.case.name} | {r.code} | {msg} | {'yes' if r.passed else '**no**'} |")
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated group name fragments (bvh, frame, body, smpl, ...)")
    ap.add_argument("--md", type=Path, help="write the markdown table here")
    ap.add_argument("--work", type=Path, help="work folder (default: a temporary one)")
    add_data_argument(ap)
    args = ap.parse_args()
    groups = set(args.only.split(",")) if args.only else None
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        if args.work and work.exists():
            shutil.rmtree(work)
        results = run_all(work, groups, data=args.data)
    text = markdown(results)
    print(text)
    if args.md:
        args.md.write_text(text)
    return 0 if all(r.passed for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
