"""Contact sheets with text labels, and atomic PNG and GIF files (pillow)."""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence

import numpy as np

from fite._util.deps import require
from fite._util.io import atomic_write
from fite.errors import ConfigError, ShapeError

log = logging.getLogger(__name__)

LABEL_PX = 12  # label font size, pixels
TITLE_PX = 16
TEXT_COLOR = (20, 20, 20)


def _check_image(name: str, image) -> np.ndarray:
    a = np.asarray(image)
    if a.dtype != np.uint8 or not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))):
        raise ShapeError(f"field {name!r} has shape {a.shape} and dtype {a.dtype}; "
                         "expected (H, W), (H, W, 3) or (H, W, 4) uint8")
    return a


def _rgb(a: np.ndarray) -> np.ndarray:
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    return a[:, :, :3]


def _font(size: int):
    font_mod = require("PIL.ImageFont", feature="text labels in pictures")
    try:
        return font_mod.load_default(size=size)
    except (TypeError, OSError, ValueError):  # pillow without FreeType: fixed bitmap font
        return font_mod.load_default()


def _draw_text(canvas: np.ndarray, texts: list[tuple[str, int, int, int, int]]) -> np.ndarray:
    """Draw (text, x0, y0, width, font_px) items, each centred in its strip of ``width`` pixels."""
    image_mod = require("PIL.Image", feature="text labels in pictures")
    draw_mod = require("PIL.ImageDraw", feature="text labels in pictures")
    im = image_mod.fromarray(canvas)
    draw = draw_mod.Draw(im)
    for text, x0, y0, width, px in texts:
        font = _font(px)
        tw = draw.textlength(text, font=font)
        draw.text((x0 + max((width - tw) / 2, 2), y0), text, fill=TEXT_COLOR, font=font)
    return np.asarray(im).copy()


def contact_sheet(
    images: Sequence[np.ndarray],
    ncols: int,
    labels: Sequence[str] | None = None,
    title: str | None = None,
    *,
    pad: int = 4,
    background: tuple[int, int, int] = (255, 255, 255),
) -> np.ndarray:
    """Tile pictures into one, row by row, with an optional label above each and a title.

    Args:
        images: pictures, each (h, w, 3) (or (h, w) / (h, w, 4)) uint8; smaller ones are centred
            in cells of the largest size.
        ncols: pictures per row.
        labels: one short text per picture (empty strings allowed), drawn above it.
        title: one line above the whole sheet.
        pad: pixels between cells and around the sheet.
        background: RGB of the gaps.

    Returns:
        (H, W, 3) uint8 sheet.
    """
    imgs = [_rgb(_check_image(f"images[{i}]", im)) for i, im in enumerate(images)]
    if not imgs:
        raise ConfigError("contact sheet: expected at least one picture")
    if ncols < 1:
        raise ConfigError(f"contact sheet: ncols is {ncols}; expected a positive int")
    if labels is not None and len(labels) != len(imgs):
        raise ConfigError(f"contact sheet: {len(labels)} labels for {len(imgs)} pictures")
    ncols = min(ncols, len(imgs))
    nrows = -(-len(imgs) // ncols)
    ch = max(im.shape[0] for im in imgs)
    cw = max(im.shape[1] for im in imgs)
    lh = LABEL_PX + 4 if labels is not None and any(labels) else 0
    th = TITLE_PX + 8 if title else 0
    H = th + pad + nrows * (lh + ch + pad)
    W = pad + ncols * (cw + pad)
    sheet = np.full((H, W, 3), np.asarray(background, dtype=np.uint8), dtype=np.uint8)
    texts = []
    for i, im in enumerate(imgs):
        r, c = divmod(i, ncols)
        x0 = pad + c * (cw + pad)
        y0 = th + pad + r * (lh + ch + pad)
        oy, ox = (ch - im.shape[0]) // 2, (cw - im.shape[1]) // 2
        sheet[y0 + lh + oy: y0 + lh + oy + im.shape[0], x0 + ox: x0 + ox + im.shape[1]] = im
        if lh and labels[i]:
            texts.append((str(labels[i]), x0, y0 + 1, cw, LABEL_PX))
    if title:
        texts.append((title, 0, 4, W, TITLE_PX))
    return _draw_text(sheet, texts) if texts else sheet


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write a (H, W), (H, W, 3) or (H, W, 4) uint8 picture as PNG, atomically."""
    a = _check_image("image", image)
    image_mod = require("PIL.Image", feature="PNG output")
    with atomic_write(path) as f:
        image_mod.fromarray(a).save(f, format="PNG")
    log.debug("wrote %s (%dx%d)", path, a.shape[1], a.shape[0])


def save_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], fps: float) -> None:
    """Write pictures of one size as a looping GIF animation, atomically.

    Args:
        path: output file.
        frames: (H, W, 3) uint8 pictures, all the same size.
        fps: frames per second (GIF stores 10 ms steps, so the rate is rounded).
    """
    arrs = [_rgb(_check_image(f"frames[{i}]", fr)) for i, fr in enumerate(frames)]
    if not arrs:
        raise ConfigError(f"{path}: a GIF needs at least one frame")
    if any(a.shape != arrs[0].shape for a in arrs):
        raise ShapeError(f"{path}: GIF frames differ in size; expected all {arrs[0].shape}")
    if not (np.isfinite(fps) and fps > 0):
        raise ConfigError(f"{path}: fps is {fps}; expected a positive number")
    image_mod = require("PIL.Image", feature="GIF output")
    ims = [image_mod.fromarray(a) for a in arrs]
    duration = max(int(round(1000.0 / fps / 10.0)) * 10, 20)
    with atomic_write(path) as f:
        ims[0].save(f, format="GIF", save_all=True, append_images=ims[1:], duration=duration,
                    loop=0)
    log.debug("wrote %s (%d frames, %d ms each)", path, len(ims), duration)
