"""Stage 2, the point avatar (method §4.3–§4.7, §7.2): pose U-Nets on posmaps, decoder and corrector,
auto-decoded per-point features, local transformations, losses, training, animation and fitting."""

from __future__ import annotations

from fite.avatar.animate import Prediction, animate_sequence, evaluate_frames, predict
from fite.avatar.config import PRESETS, AvatarConfig, from_dict, preset
from fite.avatar.decoder import Corrector, ShapeDecoder
from fite.avatar.fit import FitResult, fit_features, transfer_features
from fite.avatar.io import (
    latest_checkpoint,
    load_checkpoint,
    load_subject_template,
    standin_template,
    subject_data,
    write_points_ply,
)
from fite.avatar.losses import LossTerms, avatar_losses, loss_weights, nearest_indices, point_losses
from fite.avatar.model import (
    AvatarModel,
    AvatarOutput,
    GeomFeatures,
    SubjectData,
    base_output,
    build_subject_data,
    local_transforms,
    prepare_inputs,
)
from fite.avatar.run import RunFolder, find_subject, fit_outfit, load_run, train_run
from fite.avatar.train import TrainFrame, TrainState, load_frames, train_avatar
from fite.avatar.unet import PoseUNet, sample_features, unet_depth

__all__ = [
    "AvatarConfig", "PRESETS", "preset", "from_dict",
    "PoseUNet", "sample_features", "unet_depth", "ShapeDecoder", "Corrector",
    "AvatarModel", "AvatarOutput", "GeomFeatures", "SubjectData", "build_subject_data",
    "local_transforms", "prepare_inputs", "base_output",
    "nearest_indices", "point_losses", "avatar_losses", "loss_weights", "LossTerms",
    "TrainFrame", "TrainState", "load_frames", "train_avatar",
    "Prediction", "predict", "animate_sequence", "evaluate_frames",
    "FitResult", "fit_features", "transfer_features",
    "standin_template", "load_subject_template", "subject_data", "latest_checkpoint",
    "load_checkpoint", "write_points_ply", "RunFolder", "train_run", "load_run", "find_subject", "fit_outfit",
]
