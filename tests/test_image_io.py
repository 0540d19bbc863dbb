"""Reading user images: round trips for every supported format, one clear UserError for every bad input."""

import os

import numpy as np
import pytest
from PIL import Image

from experiments.cli_support import UserError
from experiments.image_io import MIN_SIDE, read_image, validate_image


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def test_grey_png_round_trip(tmp_path, rng):
    pixels = rng.integers(0, 256, size=(20, 30), dtype=np.uint8)
    path = tmp_path / "grey.png"
    Image.fromarray(pixels, mode="L").save(path)
    image = read_image(path)
    assert image.shape == (20, 30) and image.dtype == np.float32
    np.testing.assert_allclose(image, pixels / 255.0, atol=1e-7)


def test_16_bit_png_is_scaled_by_65535(tmp_path, rng):
    pixels = rng.integers(0, 65536, size=(16, 12), dtype=np.uint16)
    path = tmp_path / "grey16.png"
    Image.fromarray(pixels).save(path)
    image = read_image(path)
    assert image.shape == (16, 12)
    np.testing.assert_allclose(image, pixels / 65535.0, atol=1e-6)


def test_rgb_png_keeps_three_channels(tmp_path, rng):
    pixels = rng.integers(0, 256, size=(10, 14, 3), dtype=np.uint8)
    path = tmp_path / "rgb.png"
    Image.fromarray(pixels, mode="RGB").save(path)
    image = read_image(path)
    assert image.shape == (10, 14, 3)
    np.testing.assert_allclose(image, pixels / 255.0, atol=1e-7)


def test_rgba_png_drops_alpha(tmp_path, rng):
    pixels = rng.integers(0, 256, size=(9, 9, 4), dtype=np.uint8)
    path = tmp_path / "rgba.png"
    Image.fromarray(pixels, mode="RGBA").save(path)
    image = read_image(path)
    assert image.shape == (9, 9, 3)
    np.testing.assert_allclose(image, pixels[..., :3] / 255.0, atol=1e-7)


def test_jpeg_round_trip_within_compression_error(tmp_path):
    # a smooth image survives JPEG compression to within a few grey levels
    yy, xx = np.mgrid[0:32, 0:40]
    pixels = (64 + 2 * xx + yy).astype(np.uint8)
    path = tmp_path / "photo.jpg"
    Image.fromarray(pixels, mode="L").save(path, quality=95)
    image = read_image(path)
    assert image.shape == (32, 40)
    assert np.max(np.abs(image - pixels / 255.0)) < 6 / 255.0
    rgb = np.stack([pixels, pixels // 2, 255 - pixels], axis=-1)
    Image.fromarray(rgb, mode="RGB").save(tmp_path / "colour.jpeg", quality=95)
    colour = read_image(tmp_path / "colour.jpeg")
    assert colour.shape == (32, 40, 3)
    assert np.max(np.abs(colour - rgb / 255.0)) < 10 / 255.0


@pytest.mark.parametrize("shape", [(12, 9), (12, 9, 3), (12, 9, 1), (12, 9, 4)])
def test_npy_float_round_trip(tmp_path, rng, shape):
    values = rng.uniform(0, 1, size=shape).astype(np.float64)
    path = tmp_path / "image.npy"
    np.save(path, values)
    image = read_image(path)
    expected = values[..., 0] if shape[-1] == 1 and len(shape) == 3 else values[..., :3] if len(shape) == 3 else values
    assert image.dtype == np.float32 and image.shape == expected.shape
    np.testing.assert_allclose(image, expected, rtol=1e-6)


def test_npy_integer_arrays_are_scaled_by_bit_depth(tmp_path):
    u8 = np.full((8, 8), 51, np.uint8)
    u16 = np.full((8, 8), 13107, np.uint16)
    i64 = np.full((8, 8), 102, np.int64)
    for name, arr, value in (("u8", u8, 0.2), ("u16", u16, 0.2), ("i64", i64, 0.4)):
        np.save(tmp_path / f"{name}.npy", arr)
        np.testing.assert_allclose(read_image(tmp_path / f"{name}.npy"), value, rtol=1e-6)


def expect_user_error(path, *words):
    with pytest.raises(UserError) as info:
        read_image(path)
    message = str(info.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message
    return message


def test_missing_file(tmp_path):
    expect_user_error(tmp_path / "nope.png", "does not exist")


def test_directory_is_not_an_image(tmp_path):
    expect_user_error(tmp_path, "directory")


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root can read any file")
def test_unreadable_file(tmp_path):
    path = tmp_path / "secret.png"
    Image.fromarray(np.zeros((10, 10), np.uint8)).save(path)
    path.chmod(0)
    try:
        expect_user_error(path, "permission denied")
    finally:
        path.chmod(0o600)


def test_permission_errors_are_one_line(tmp_path, monkeypatch):
    # the same check as above, for runs as root (which bypasses file modes): fake the OS refusal
    import PIL.Image

    Image.fromarray(np.zeros((10, 10), np.uint8)).save(tmp_path / "locked.png")
    np.save(tmp_path / "locked.npy", np.zeros((10, 10)))

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(PIL.Image, "open", refuse)
    expect_user_error(tmp_path / "locked.png", "permission denied")
    monkeypatch.setattr("builtins.open", refuse)
    expect_user_error(tmp_path / "locked.npy", "permission denied")


def test_text_file_is_not_an_image(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("this is not a picture\n")
    expect_user_error(path, "not an image")


def test_truncated_png_is_damaged(tmp_path):
    path = tmp_path / "cut.png"
    Image.fromarray(np.arange(4096, dtype=np.uint32).reshape(64, 64).astype(np.uint8)).save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    expect_user_error(path, "damaged")


def test_garbage_npy(tmp_path):
    path = tmp_path / "bad.npy"
    path.write_bytes(b"\x00\x01garbage" * 10)
    expect_user_error(path, "not a valid .npy")


def test_pickled_npy_is_refused(tmp_path):
    path = tmp_path / "objects.npy"
    np.save(path, np.array([{"a": 1}] * 64, dtype=object).reshape(8, 8), allow_pickle=True)
    expect_user_error(path, "Python objects")


def test_npz_renamed_to_npy(tmp_path):
    path = tmp_path / "archive.npy"
    with open(path, "wb") as handle:
        np.savez(handle, a=np.zeros((8, 8)))
    expect_user_error(path, ".npz")


@pytest.mark.parametrize("shape, words", [
    ((64,), ["1-D"]),
    ((2, 8, 8, 3), ["4-D"]),
    ((8, 8, 2), ["got 2"]),
    ((8, 8, 5), ["got 5"]),
])
def test_wrong_dimensions(tmp_path, shape, words):
    path = tmp_path / "shape.npy"
    np.save(path, np.zeros(shape, np.float32))
    expect_user_error(path, *words)


@pytest.mark.parametrize("bad, word", [(np.nan, "NaN"), (np.inf, "inf"), (-np.inf, "inf")])
def test_non_finite_pixels(tmp_path, bad, word):
    values = np.full((10, 10), 0.5)
    values[3, 4] = bad
    path = tmp_path / "nonfinite.npy"
    np.save(path, values)
    expect_user_error(path, word, "finite")


@pytest.mark.parametrize("shape", [(0, 0), (0, 12), (12, 0, 3)])
def test_empty_image(tmp_path, shape):
    path = tmp_path / "empty.npy"
    np.save(path, np.zeros(shape))
    expect_user_error(path, "empty")


def test_one_by_one_png_is_too_small(tmp_path):
    path = tmp_path / "dot.png"
    Image.fromarray(np.zeros((1, 1), np.uint8)).save(path)
    expect_user_error(path, "1x1", f"{MIN_SIDE}x{MIN_SIDE}")
    np.save(tmp_path / "thin.npy", np.zeros((MIN_SIDE - 1, 100)))
    expect_user_error(tmp_path / "thin.npy", "at least")
    # the minimum itself is fine
    np.save(tmp_path / "ok.npy", np.zeros((MIN_SIDE, MIN_SIDE)))
    assert read_image(tmp_path / "ok.npy").shape == (MIN_SIDE, MIN_SIDE)


@pytest.mark.parametrize("lo, hi", [(-0.1, 0.5), (0.0, 255.0)])
def test_float_values_outside_unit_interval(tmp_path, lo, hi):
    values = np.linspace(lo, hi, 100).reshape(10, 10)
    path = tmp_path / "range.npy"
    np.save(path, values)
    expect_user_error(path, "[0, 1]")


def test_integers_outside_8_bit_range(tmp_path):
    path = tmp_path / "ints.npy"
    np.save(path, np.arange(100, dtype=np.int32).reshape(10, 10) * 10)
    expect_user_error(path, "uint8")


def test_non_numeric_arrays(tmp_path):
    path = tmp_path / "strings.npy"
    np.save(path, np.full((8, 8), "a"))
    expect_user_error(path, "numbers")
    with pytest.raises(UserError, match="real"):
        validate_image(np.ones((8, 8), np.complex64))
