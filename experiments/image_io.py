"""Reading a user's image: PNG/JPEG (anything Pillow reads) or a NumPy ``.npy`` array.

The model sees pixel values in ``[0, 1]`` (DESIGN.md, "Coordinates"): a grey image becomes an ``(H, W)``
float32 array, a colour image ``(H, W, 3)`` (an alpha channel is dropped: the model has no notion of
transparency). Integer pixels are scaled by their bit depth,

    8-bit: y = v / 255,        16-bit: y = v / 65535,

and a float ``.npy`` array must already lie in ``[0, 1]``. Out-of-range floats are *rejected*, not
rescaled: a min-max rescale would silently change the contrast the appearance prior was set for, and
the user who stored e.g. values in ``[0, 255]`` as floats is better told than guessed at.

Every problem a user can cause is one ``UserError`` line naming the file and the problem: a missing or
unreadable file, a file that is no image, wrong dimensions (1-D, 4-D or more, 2 or more than 4
channels), NaN/inf pixels, an empty image or one smaller than ``MIN_SIDE x MIN_SIDE`` pixels. The
minimum of 8 pixels a side is the smallest image on which an object of the smallest sensible size
(radius >= 2) still has background around it; below that, the scene model has nothing to separate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.cli_support import UserError

MIN_SIDE = 8
"""Smallest accepted height and width, in pixels."""

NPY_SUFFIXES = (".npy",)


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as float32 values in ``[0, 1]``: ``(H, W)`` grey or ``(H, W, 3)`` colour.

    ``.npy`` files are loaded with NumPy (no pickles); everything else goes through Pillow. Raises
    ``UserError`` with one line for every bad input (see the module docstring).
    """
    path = Path(path)
    name = str(path)
    if not path.exists():
        raise UserError(f"image file {name!r} does not exist")
    if path.is_dir():
        raise UserError(f"image file {name!r} is a directory, not a file")
    if path.suffix.lower() in NPY_SUFFIXES:
        array = read_npy(path)
    else:
        array = _read_with_pillow(path)
    return validate_image(array, source=name)


def validate_image(array: np.ndarray, source: str = "image") -> np.ndarray:
    """Check and normalise an in-memory image the same way ``read_image`` does.

    Accepts ``(H, W)``, ``(H, W, 1)``, ``(H, W, 3)`` or ``(H, W, 4)`` arrays of bool, unsigned 8/16-bit
    integers (scaled by 255 / 65535), other integers within ``[0, 255]`` (scaled as 8-bit) or floats in
    ``[0, 1]``. Returns float32 ``(H, W)`` or ``(H, W, 3)``.
    """
    array = np.asarray(array)
    if array.dtype == object or not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
        raise UserError(f"{source}: pixel values must be numbers, got dtype {array.dtype}")
    if np.iscomplexobj(array):
        raise UserError(f"{source}: pixel values must be real numbers, got dtype {array.dtype}")
    if array.ndim not in (2, 3):
        raise UserError(f"{source}: expected a 2-D grey (H, W) or 3-D colour (H, W, 3) image, "
                        f"got a {array.ndim}-D array of shape {array.shape}")
    if array.ndim == 3:
        channels = array.shape[2]
        if channels not in (1, 3, 4):
            raise UserError(f"{source}: expected 1, 3 (RGB) or 4 (RGBA) channels, got {channels} "
                            f"(shape {array.shape})")
        array = array[..., 0] if channels == 1 else array[..., :3]
    height, width = array.shape[:2]
    if height == 0 or width == 0:
        raise UserError(f"{source}: the image is empty (shape {array.shape})")
    if height < MIN_SIDE or width < MIN_SIDE:
        raise UserError(f"{source}: the image is {height}x{width} pixels; at least {MIN_SIDE}x{MIN_SIDE} is needed")
    return _to_unit_float(array, source)


def _to_unit_float(array: np.ndarray, source: str) -> np.ndarray:
    if array.dtype == bool:
        return array.astype(np.float32)
    if np.issubdtype(array.dtype, np.integer):
        if array.dtype == np.uint8:
            return (array / 255.0).astype(np.float32)
        if array.dtype == np.uint16:
            return (array / 65535.0).astype(np.float32)
        lo, hi = int(array.min()), int(array.max())
        if lo < 0 or hi > 255:
            raise UserError(f"{source}: integer pixels must be uint8, uint16 or within [0, 255]; "
                            f"got dtype {array.dtype} with values in [{lo}, {hi}]")
        return (array / 255.0).astype(np.float32)
    finite = np.isfinite(array)
    if not finite.all():
        bad = int((~finite).sum())
        kinds = [k for k, m in (("NaN", np.isnan(array)), ("inf", np.isinf(array))) if m.any()]
        raise UserError(f"{source}: {bad} pixel(s) are {'/'.join(kinds)}; every pixel must be a finite number")
    lo, hi = float(array.min()), float(array.max())
    if lo < 0.0 or hi > 1.0:
        raise UserError(f"{source}: float pixel values must lie in [0, 1], got [{lo:.6g}, {hi:.6g}] "
                        f"(divide 8-bit data by 255)")
    return array.astype(np.float32)


def read_npy(path: Path) -> np.ndarray:
    """The array in a ``.npy`` file (no pickles), or a ``UserError`` naming what is wrong with the file."""
    try:
        with open(path, "rb") as handle:
            magic = handle.read(6)
    except PermissionError:
        raise UserError(f"image file {str(path)!r} cannot be read: permission denied") from None
    except OSError as err:
        raise UserError(f"image file {str(path)!r} cannot be read: {err.strerror or err}") from None
    if magic.startswith(b"PK"):
        raise UserError(f"image file {str(path)!r} is an .npz archive, not a single .npy array")
    if magic != b"\x93NUMPY":
        # np.load would take any other bytes for a pickle and give a misleading message
        raise UserError(f"image file {str(path)!r} cannot be used: it is not a valid .npy file")
    try:
        loaded = np.load(path, allow_pickle=False)
    except PermissionError:
        raise UserError(f"image file {str(path)!r} cannot be read: permission denied") from None
    except OSError as err:
        raise UserError(f"image file {str(path)!r} cannot be read: {err.strerror or err}") from None
    except ValueError as err:
        reason = "it holds Python objects" if "allow_pickle" in str(err) else f"it is not a valid .npy file ({_first_line(err)})"
        raise UserError(f"image file {str(path)!r} cannot be used: {reason}") from None
    return loaded


def _read_with_pillow(path: Path) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            return _pillow_to_array(img)
    except Image.DecompressionBombError as err:
        raise UserError(f"image file {str(path)!r} is too large to read safely: {_first_line(err)}") from None
    except UnidentifiedImageError:
        raise UserError(f"image file {str(path)!r} is not an image Pillow can read (PNG, JPEG, ...)") from None
    except PermissionError:
        raise UserError(f"image file {str(path)!r} cannot be read: permission denied") from None
    except (OSError, SyntaxError, ValueError) as err:
        # truncated or corrupt data surfaces as OSError/SyntaxError from Pillow's decoders
        raise UserError(f"image file {str(path)!r} is damaged or unreadable: {_first_line(err)}") from None


def _pillow_to_array(img) -> np.ndarray:
    mode = img.mode
    if mode in ("I;16", "I;16B", "I;16L"):
        return np.asarray(img, dtype=np.uint16)
    if mode == "I":
        # Pillow opens 16-bit PNGs as 32-bit "I"; values above 16 bits would be a different format.
        data = np.asarray(img, dtype=np.int64)
        if data.min() < 0 or data.max() > 65535:
            raise ValueError("32-bit integer pixels outside the 16-bit range are not supported")
        return data.astype(np.uint16)
    if mode == "F":
        return np.asarray(img, dtype=np.float32)
    if mode in ("1", "L"):
        return np.asarray(img.convert("L"), dtype=np.uint8)
    if mode == "LA":
        return np.asarray(img.convert("L"), dtype=np.uint8)
    # palette, CMYK, YCbCr, RGBA, ...: 8-bit RGB (alpha dropped)
    return np.asarray(img.convert("RGB"), dtype=np.uint8)


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return lines[0] if lines else type(err).__name__
