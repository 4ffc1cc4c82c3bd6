"""Stage 2, the point avatar (method §4.3–§4.7, §7.2): pose U-Nets on posmaps, decoder and corrector,
auto-decoded per-point features, local transformations, losses, training, animation and fitting."""

from __future__ import annotations

from fite._util.lazy import lazy_exports

_LAZY = {
    "Prediction": "fite.avatar.animate",
    "animate_sequence": "fite.avatar.animate",
    "evaluate_frames": "fite.avatar.animate",
    "predict": "fite.avatar.animate",
    "PRESETS": "fite.avatar.config",
    "AvatarConfig": "fite.avatar.config",
    "from_dict": "fite.avatar.config",
    "preset": "fite.avatar.config",
    "Corrector": "fite.avatar.decoder",
    "ShapeDecoder": "fite.avatar.decoder",
    "FitResult": "fite.avatar.fit",
    "fit_features": "fite.avatar.fit",
    "transfer_features": "fite.avatar.fit",
    "latest_checkpoint": "fite.avatar.io",
    "load_checkpoint": "fite.avatar.io",
    "load_subject_template": "fite.avatar.io",
    "standin_template": "fite.avatar.io",
    "subject_data": "fite.avatar.io",
    "write_points_ply": "fite.avatar.io",
    "LossTerms": "fite.avatar.losses",
    "avatar_losses": "fite.avatar.losses",
    "loss_weights": "fite.avatar.losses",
    "nearest_indices": "fite.avatar.losses",
    "point_losses": "fite.avatar.losses",
    "AvatarModel": "fite.avatar.model",
    "AvatarOutput": "fite.avatar.model",
    "GeomFeatures": "fite.avatar.model",
    "SubjectData": "fite.avatar.model",
    "base_output": "fite.avatar.model",
    "build_subject_data": "fite.avatar.model",
    "local_transforms": "fite.avatar.model",
    "prepare_inputs": "fite.avatar.model",
    "RunFolder": "fite.avatar.run",
    "find_subject": "fite.avatar.run",
    "fit_outfit": "fite.avatar.run",
    "load_run": "fite.avatar.run",
    "train_run": "fite.avatar.run",
    "TrainFrame": "fite.avatar.train",
    "TrainState": "fite.avatar.train",
    "load_frames": "fite.avatar.train",
    "train_avatar": "fite.avatar.train",
    "PoseUNet": "fite.avatar.unet",
    "sample_features": "fite.avatar.unet",
    "unet_depth": "fite.avatar.unet",
}
"""Exported name -> the module that defines it, imported on first use (``fite._util.lazy``)."""

__getattr__, __dir__ = lazy_exports(__name__, _LAZY)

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
