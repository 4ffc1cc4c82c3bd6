"""``benchmarks/gpu_check.py`` stays ready for a GPU machine: its tiny case runs on the CPU."""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _load():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_gpu_check_runs_its_tiny_case_on_the_cpu(tmp_path, capsys):
    out = tmp_path / "check.json"
    res = _load().main(["--device", "cpu", "--tiny", "--repeats", "1", "--json", str(out)])
    assert json.loads(out.read_text()) == json.loads(capsys.readouterr().out)
    agree = res["agreement"]
    assert set(agree) >= {"occupancy_forward", "template_step_loss", "fite_forward", "fite_step_loss",
                          "pop_forward", "pop_step_loss", "skinning_field_max_abs", "broyden_valid_agreement"}
    assert agree["broyden_valid_agreement"] == 1.0  # the CPU against itself: identical
    assert all(v == 0.0 for k, v in agree.items() if k != "broyden_valid_agreement"), agree
    assert res["template"]["per_step_s"] > 0 and res["template"]["pool_step_s"] > 0
    for method in ("fite", "pop"):
        assert res["avatar"][method]["train_step_s"] > 0 and res["avatar"][method]["inference_frames_per_s"] > 0
    assert res["gpu_utilisation"] is None and "peak_memory_gb" not in res
    assert res["snarf"]["train_step_s"] > 0 and res["snarf"]["first_loss_relative"] == 0.0
    assert math.isfinite(res["projected_paper_run_h"]) and res["projected_paper_run_h"] > 0


def test_projection_counts_every_stage():
    mod = _load()
    hours = mod.projected_hours({"per_step_s": 0.1}, {"fite": {"train_step_s": 0.5, "batch": 4}}, 36.0)
    assert hours == pytest.approx((36 + 3 * 8000 * 0.1 + 401 * 48 * 0.5) / 3600)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_agrees_with_the_cpu():
    agree = _load().main(["--device", "cuda", "--tiny", "--repeats", "1"])["agreement"]
    assert agree["occupancy_forward"] <= 1e-5 and agree["fite_forward"] <= 1e-5 and agree["pop_forward"] <= 1e-5
    assert agree["template_step_loss"] <= 1e-4 and agree["fite_step_loss"] <= 1e-4 and agree["pop_step_loss"] <= 1e-4
    assert agree["skinning_field_max_abs"] <= 1e-5
