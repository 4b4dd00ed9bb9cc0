"""Photo input: real RAW (black level, Bayer binning, saturation), refusals, TIFF/PNG/JPEG/arrays,
colour, rectification and area binning."""

import re
import struct
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch

from torchperiscope._checks import PeriscopeError
from torchperiscope.camera import (
    _srgb_decode,
    bin_area,
    check_frame,
    flat_field,
    load_photo,
    rectify,
    repair_impulses,
    subtract_ambient,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DNG = DATA / "Blackmagic.dng"
NEF = DATA / "Nikon_uncompressed.nef"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"sample camera file not found: {path} (the shared data folder next to the repository)")
    return path


def _save_npy(path: Path, arr: np.ndarray) -> Path:
    np.save(path, arr)
    return path


@pytest.fixture(scope="module")
def dng_photo():  # a natural scene, not a wall: the impulse repair would flatten some of its texture
    return load_photo(_need(DNG), dtype=torch.float64, impulses=None)


# ---------------------------------------------------------------- RAW
def test_dng_black_level_and_bayer_binning(dng_photo):
    import rawpy

    with rawpy.imread(str(DNG)) as raw:  # the file's default crop starts at row 8, column 16
        crop = raw.raw_image_visible[8:14, 16:26].astype(np.float64)
        colors = raw.raw_colors_visible[8:14, 16:26].copy()
        black = np.asarray(raw.black_level_per_channel, dtype=np.float64)[colors]
        white = float(raw.white_level)
        desc = raw.color_desc.decode()
    norm = (crop - black) / (white - black)
    expected = np.zeros((3, 3, 5))
    for i in range(2):
        for j in range(2):
            letter = desc[colors[i, j]]
            site = norm[i::2, j::2]
            if letter == "R":
                expected[0] = site
            elif letter == "B":
                expected[2] = site
            else:
                expected[1] += site / 2
    photo = dng_photo
    assert tuple(photo.image.shape) == (3, 1080, 2048) and tuple(photo.valid.shape) == (1, 1080, 2048)
    assert photo.meta["raw_crop"] == [8, 16, 2160, 4096]
    np.testing.assert_allclose(photo.image[:, :3, :5].numpy(), expected.clip(min=0), rtol=0, atol=1e-12)
    assert photo.meta["black_level"] == [512.0] * 4 and photo.meta["white_level"] == 65535.0
    assert photo.meta["bayer_pattern"] == "RGGB" and photo.meta["format"] == "raw"
    assert photo.meta["exposure_factor"] == 1.0 and photo.meta["exposure_time"] is None  # not in this file
    # outside the crop the last 4 sensor columns read 0, below the black level: cropped away
    assert photo.meta["negative_fraction"] == 0.0 and float(photo.image.min()) >= 0.0


def test_a_raw_frame_without_its_exposure_time_is_warned(dng_photo):
    """The Blackmagic sample has no exposure time: photo and frame cannot be normalized to one
    exposure, and check_frame says that it takes them as exposed alike."""
    with pytest.warns(UserWarning, match=r"photo.ambient: no exposure time in .*Blackmagic.dng"):
        check_frame(dng_photo, dng_photo, "photo.ambient")


def test_dng_saturation_mask(dng_photo):
    import rawpy

    with rawpy.imread(str(DNG)) as raw:
        data = raw.raw_image_visible[8:2168, 16:4112].astype(np.float64)
        colors = raw.raw_colors_visible[8:2168, 16:4112]
        black = np.asarray(raw.black_level_per_channel, dtype=np.float64)[colors]
        white = float(raw.white_level)
    site = (data >= white) | ((data - black) / (white - black) >= 0.98)
    expected = site[0::2, 0::2] | site[0::2, 1::2] | site[1::2, 0::2] | site[1::2, 1::2]
    assert 100 < expected.sum() < 10_000  # the file does hold saturated highlights
    np.testing.assert_array_equal(~dng_photo.valid[0].numpy(), expected)
    assert dng_photo.meta["saturated_fraction"] == pytest.approx(expected.mean(), abs=1e-15)


def test_nef_stack_is_refused():
    with pytest.raises(
        PeriscopeError, match=r"Nikon_uncompressed.nef: not a 2x2 Bayer mosaic .*\(593, 869, 4\)"
    ):
        load_photo(_need(NEF))


def test_truncated_raw_names_the_file(tmp_path):
    cut = tmp_path / "cut.dng"
    cut.write_bytes(_need(DNG).read_bytes()[: DNG.stat().st_size // 2])
    with pytest.raises(PeriscopeError, match=r"cut.dng: cannot read the RAW file \(LibRaw"):
        load_photo(cut)
    junk = tmp_path / "junk.cr2"
    junk.write_bytes(b"not a raw file" * 10)
    with pytest.raises(PeriscopeError, match="junk.cr2: cannot read the RAW file"):
        load_photo(junk)


# ---------------------------------------------------------------- TIFF / PNG / JPEG
def test_linear_16bit_tiff(tmp_path, gen):
    import tifffile

    arr = torch.randint(0, 60000, (37, 31, 3), generator=gen).numpy().astype(np.uint16)
    arr[4, 5, 1] = 65535  # one saturated channel masks the pixel
    tifffile.imwrite(tmp_path / "p.tif", arr, photometric="rgb")
    photo = load_photo(tmp_path / "p.tif", dtype=torch.float64)
    np.testing.assert_array_equal(photo.image.numpy(), np.moveaxis(arr, -1, 0) / 65535.0)
    expected_invalid = (arr / 65535.0 >= 0.98).any(axis=-1)
    assert expected_invalid[4, 5] and photo.meta["encoding"] == "linear16"
    np.testing.assert_array_equal(~photo.valid[0].numpy(), expected_invalid)


def test_all_saturated_photo_is_refused(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "white.tif", np.full((9, 11, 3), 65535, np.uint16), photometric="rgb")
    with pytest.raises(PeriscopeError, match=r"white.tif: every pixel is saturated \(>= 0.98"):
        load_photo(tmp_path / "white.tif")


def test_srgb_decoding_numbers():
    np.testing.assert_allclose(
        _srgb_decode(np.array([0.0, 0.04045, 0.5, 1.0])), [0, 0.04045 / 12.92, 0.21404, 1], atol=5e-6
    )


def test_8bit_png_is_decoded_with_a_warning(tmp_path):
    import imageio.v3 as iio

    arr = np.zeros((5, 7, 3), np.uint8)
    arr[..., 0], arr[..., 1], arr[..., 2] = 128, 200, 10
    arr[3, 4, 2] = 253  # decodes to 0.982 >= saturation
    iio.imwrite(tmp_path / "p.png", arr)
    with pytest.warns(UserWarning, match="8-bit sRGB input"):
        photo = load_photo(tmp_path / "p.png", dtype=torch.float64)
    expected = [((v / 255 + 0.055) / 1.055) ** 2.4 for v in (128, 200)] + [10 / 255 / 12.92]
    np.testing.assert_allclose(photo.image[:, 0, 0].numpy(), expected, rtol=1e-6)
    assert (~photo.valid[0]).nonzero().tolist() == [[3, 4]] and photo.meta["encoding"] == "srgb8"
    assert photo.meta["warnings"] == [photo.meta["warnings"][0]] and "penumbra" in photo.meta["warnings"][0]


def _write_png16(path: Path, arr: np.ndarray) -> None:
    """A minimal 16-bit RGB PNG (Pillow cannot write one)."""
    h, w, _ = arr.shape
    raw = b"".join(b"\x00" + arr[i].astype(">u2").tobytes() for i in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", w, h, 16, 2, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def test_16bit_png_is_refused_not_truncated(tmp_path):
    _write_png16(tmp_path / "p16.png", np.full((5, 7, 3), 1000, np.uint16))
    with pytest.raises(PeriscopeError, match="p16.png: 16-bit PNG is not supported"):
        load_photo(tmp_path / "p16.png")


def test_tiff_must_hold_one_rgb_image(tmp_path):
    """Multi-page TIFFs (a thumbnail first, a stack), a RAW file renamed .tif and colour models other
    than RGB are refused; a 16-bit TIFF named .png is read as the TIFF it is, not cut to 8 bits."""
    import tifffile

    full = np.full((8, 10, 3), 30000, np.uint16)
    with tifffile.TiffWriter(tmp_path / "thumb.tif") as tif:
        tif.write(np.zeros((4, 5, 3), np.uint8), photometric="rgb")
        tif.write(full, photometric="rgb")
    with pytest.raises(
        PeriscopeError,
        match=r"thumb.tif: expected a TIFF holding one image, found 2 .*pages: 4x5x3 uint8, 8x10x3 uint16\)$",
    ):
        load_photo(tmp_path / "thumb.tif")
    tifffile.imwrite(tmp_path / "stack.tif", np.stack([full, full]), photometric="rgb")
    with pytest.raises(PeriscopeError, match="stack.tif: expected a TIFF holding one image, found 2"):
        load_photo(tmp_path / "stack.tif")
    nef = tmp_path / "nef.tif"
    nef.write_bytes(_need(NEF).read_bytes())  # a NEF is a TIFF whose first page is an 8-bit preview
    with pytest.raises(
        PeriscopeError, match="nef.tif: expected a TIFF holding one image.*give it its RAW suffix"
    ):
        load_photo(nef)
    tifffile.imwrite(tmp_path / "cmyk.tif", np.zeros((8, 10, 4), np.uint8), photometric="separated")
    with pytest.raises(
        PeriscopeError, match="cmyk.tif: expected an RGB or RGBA TIFF, found colour model SEPARATED"
    ):
        load_photo(tmp_path / "cmyk.tif")
    tifffile.imwrite(tmp_path / "grey.tif", full[..., 0], photometric="minisblack")
    with pytest.raises(
        PeriscopeError, match="grey.tif: expected an RGB or RGBA TIFF, found colour model MINISBLACK"
    ):
        load_photo(tmp_path / "grey.tif")
    tifffile.imwrite(
        tmp_path / "planar.tif", np.moveaxis(full, -1, 0), photometric="rgb", planarconfig="separate"
    )
    assert torch.equal(
        load_photo(tmp_path / "planar.tif", dtype=torch.float64).image[:, 0, 0],
        torch.full((3,), 30000 / 65535, dtype=torch.float64),
    )
    named = tmp_path / "tiff.png"
    named.write_bytes((tmp_path / "planar.tif").read_bytes())
    photo = load_photo(named, dtype=torch.float64)
    assert photo.meta["format"] == "tiff" and photo.meta["encoding"] == "linear16"
    assert float(photo.image.max()) == 30000 / 65535


def test_unreadable_and_unsupported_files(tmp_path):
    (tmp_path / "bad.jpg").write_bytes(b"garbage")
    with pytest.raises(PeriscopeError, match="bad.jpg: cannot read the image"):
        load_photo(tmp_path / "bad.jpg")
    (tmp_path / "p.bmpx").write_bytes(b"")
    with pytest.raises(PeriscopeError, match="p.bmpx: unsupported photo format '.bmpx'"):
        load_photo(tmp_path / "p.bmpx")
    with pytest.raises(PeriscopeError, match="absent.npy: no such photo file"):
        load_photo(tmp_path / "absent.npy")
    (tmp_path / "bad.npy").write_bytes(b"garbage")
    with pytest.raises(PeriscopeError, match="bad.npy: not a NumPy file"):
        load_photo(tmp_path / "bad.npy")
    with pytest.raises(PeriscopeError, match=r"empty.npy: empty image \(0 x 5 pixels\)"):
        load_photo(_save_npy(tmp_path / "empty.npy", np.zeros((0, 5, 3))))
    (tmp_path / "nan.pfm").write_bytes(b"PF\n2 2\nnan\n" + bytes(48))
    with pytest.raises(PeriscopeError, match=r"nan.pfm: bad Portable Float Map header \(2 x 2, scale nan\)"):
        load_photo(tmp_path / "nan.pfm")


def test_corrupt_and_oversized_array_files(tmp_path):
    """A corrupt or truncated .npz, and .npy headers declaring more data than the file holds or an
    absurd size, are refused naming the file, before any allocation."""
    np.savez(tmp_path / "p.npz", image=np.ones((8, 9, 3)))
    data = bytearray((tmp_path / "p.npz").read_bytes())
    data[200] ^= 0xFF  # inside the stored (uncompressed) array: its CRC no longer matches
    (tmp_path / "crc.npz").write_bytes(bytes(data))
    with pytest.raises(PeriscopeError, match=r"crc.npz: cannot read the array \(BadZipFile: Bad CRC-32"):
        load_photo(tmp_path / "crc.npz")
    (tmp_path / "cut.npz").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(PeriscopeError, match=r"cut.npz: cannot read the array \(BadZipFile"):
        load_photo(tmp_path / "cut.npz")
    cut = _save_npy(tmp_path / "cut.npy", np.ones((8, 9, 3)))
    cut.write_bytes(cut.read_bytes()[:-8])
    with pytest.raises(
        PeriscopeError,
        match=r"cut.npy: truncated array: the header declares \(8, 9, 3\) float64 \(1728 bytes\), the file "
        r"holds 1720",
    ):
        load_photo(cut)
    with open(tmp_path / "huge.npy", "wb") as f:
        header = {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000, 3)}
        np.lib.format.write_array_header_1_0(f, header)
        f.write(bytes(100))
    with pytest.raises(
        PeriscopeError,
        match=r"huge.npy: the header declares a \(100000, 100000, 3\) float32 array of 112 GiB",
    ):
        load_photo(tmp_path / "huge.npy")
    with zipfile.ZipFile(tmp_path / "huge.npz", "w") as z:
        z.writestr("image.npy", (tmp_path / "huge.npy").read_bytes())
    with pytest.raises(PeriscopeError, match=r"huge.npz: 'image': the header declares .* 112 GiB"):
        load_photo(tmp_path / "huge.npz")


# ---------------------------------------------------------------- arrays
def test_npy_round_trip_both_layouts(tmp_path, gen):
    img = torch.rand(3, 37, 31, generator=gen, dtype=torch.float64)
    hwc = load_photo(_save_npy(tmp_path / "hwc.npy", img.permute(1, 2, 0).numpy()), dtype=torch.float64)
    chw = load_photo(_save_npy(tmp_path / "chw.npy", img.numpy()), dtype=torch.float64)
    assert torch.equal(hwc.image, img) and torch.equal(chw.image, img) and bool(hwc.valid.all())
    assert hwc.image.dtype == torch.float64 and load_photo(tmp_path / "hwc.npy").image.dtype == torch.float32
    np.savez(tmp_path / "p.npz", image=img.numpy(), other=np.zeros(2))
    assert torch.equal(load_photo(tmp_path / "p.npz", dtype=torch.float64).image, img)
    np.savez(tmp_path / "two.npz", a=img.numpy(), b=img.numpy())
    with pytest.raises(
        PeriscopeError, match=r"two.npz: expected one array or one named 'image', found \['a', 'b'\]"
    ):
        load_photo(tmp_path / "two.npz")


@pytest.mark.parametrize("shape", [(37, 31), (37, 31, 4), (4, 37, 31), (2, 37, 31, 3)])
def test_wrong_array_shape(tmp_path, shape):
    f = _save_npy(tmp_path / "p.npy", np.zeros(shape))
    with pytest.raises(
        PeriscopeError,
        match=rf"p.npy: expected an RGB array of shape \(H, W, 3\) or \(3, H, W\), got \({shape[0]}",
    ):
        load_photo(f)


def test_nan_and_integer_arrays(tmp_path):
    arr = np.ones((5, 7, 3))
    arr[1, 2, 0], arr[3, 3, 2] = np.nan, np.inf
    with pytest.raises(PeriscopeError, match="nan.npy: expected finite values, found 1 NaN and 1 Inf"):
        load_photo(_save_npy(tmp_path / "nan.npy", arr))
    with pytest.raises(PeriscopeError, match="int.npy: expected a float array, got dtype int64"):
        load_photo(_save_npy(tmp_path / "int.npy", np.ones((5, 7, 3), np.int64)))
    # finite in float64 but not in the float32 the fits square them in (1e-30: the scene came back
    # 0.65 x too dark; 1e20: Inf deep in the solver)
    for value, size in ((1e20, "large"), (1e-30, "small")):
        with pytest.raises(
            PeriscopeError,
            match=re.escape(f"far.npy: values up to {value:.3g}, too {size} for torch.float32"),
        ):
            load_photo(_save_npy(tmp_path / "far.npy", np.full((5, 7, 3), value)))
    assert load_photo(_save_npy(tmp_path / "ok.npy", np.full((5, 7, 3), 1e-15))).image.dtype == torch.float32


# ---------------------------------------------------------------- MATLAB
def _write_mat73(path: Path, variables: dict) -> Path:
    """A MATLAB v7.3 file: HDF5 behind MATLAB's 512-byte header, arrays stored transposed."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in variables.items():
            f.create_dataset(k, data=np.asarray(v).T)
    head = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Dec 17 2026 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write(head.ljust(116) + b"\0" * 8 + b"\x00\x02IM")
    return path


def test_mat_bayer_mosaic_as_the_published_files(tmp_path, gen):
    """The published experiments' layout: ``image`` an RGGB mosaic, ``shutter_speed`` x
    ``iterations`` the exposure it is divided by; v7 and v7.3 (HDF5) alike; saturation masked."""
    import scipy.io

    mosaic = (torch.rand(12, 10, generator=gen, dtype=torch.float64) * 60000).to(torch.int64).numpy()
    mosaic = mosaic.astype(np.uint16)
    mosaic[3, 4] = 65535  # a saturated G site of binned pixel (1, 2)
    variables = dict(
        image=mosaic, ground_truth=np.zeros((29, 36, 3), np.uint8), shutter_speed=0.5, iterations=4.0
    )
    scipy.io.savemat(tmp_path / "v7.mat", variables)
    m = mosaic.astype(np.float64) / 65535 / (0.5 * 4.0)
    want = np.stack([m[0::2, 0::2], (m[0::2, 1::2] + m[1::2, 0::2]) / 2, m[1::2, 1::2]])
    for f in (tmp_path / "v7.mat", _write_mat73(tmp_path / "v73.mat", variables)):
        photo = load_photo(f, dtype=torch.float64)
        assert np.allclose(photo.image.numpy(), want, rtol=1e-12)
        assert photo.meta["bayer_pattern"] == "RGGB" and photo.meta["exposure_factor"] == 0.5
        assert photo.meta["variable"] == "image" and photo.meta["frames"] == 4.0
        assert int((~photo.valid).sum()) == 1 and not bool(photo.valid[0, 1, 2])
    # a float RGB array is linear as stored, and the one array need not be called image
    rgb = torch.rand(3, 7, 5, generator=gen, dtype=torch.float64)
    scipy.io.savemat(tmp_path / "rgb.mat", dict(wall=rgb.permute(1, 2, 0).numpy()))
    photo = load_photo(tmp_path / "rgb.mat", dtype=torch.float64)
    assert torch.equal(photo.image, rgb) and bool(photo.valid.all()) and photo.meta["exposure_factor"] == 1.0


def test_mat_refusals(tmp_path):
    import scipy.io

    scipy.io.savemat(tmp_path / "two.mat", dict(a=np.ones((4, 4)), b=np.ones((4, 4))))
    with pytest.raises(
        PeriscopeError,
        match=r"two.mat: expected a variable 'image' or one numeric image array, found \['a', 'b'\]",
    ):
        load_photo(tmp_path / "two.mat")
    bad = np.ones((4, 6))
    bad[1, 1] = np.nan
    scipy.io.savemat(tmp_path / "nan.mat", dict(image=bad))
    with pytest.raises(PeriscopeError, match="nan.mat: 'image': expected finite values, found 1 NaN"):
        load_photo(tmp_path / "nan.mat")
    scipy.io.savemat(tmp_path / "dark.mat", dict(image=np.ones((4, 6)), shutter_speed=0.0))
    with pytest.raises(PeriscopeError, match="dark.mat: expected 'shutter_speed' to be one positive number"):
        load_photo(tmp_path / "dark.mat")
    with pytest.raises(
        PeriscopeError, match=r"two.mat: expected a numeric image array named 'c', found \['a', 'b'\]"
    ):
        load_photo(tmp_path / "two.mat", variable="c")
    assert load_photo(tmp_path / "two.mat", variable=("c", "b")).meta["variable"] == "b"
    with pytest.raises(
        PeriscopeError, match="variable: names a MATLAB variable, but .*p.npy is not a .mat file"
    ):
        load_photo(_save_npy(tmp_path / "p.npy", np.ones((4, 4, 3))), variable="image")
    (tmp_path / "junk.mat").write_bytes(b"MATLAB 5.0 MAT-file" + bytes(range(256)) * 3)
    with pytest.raises(PeriscopeError, match="junk.mat: cannot read the MATLAB file"):
        load_photo(tmp_path / "junk.mat")


def test_mat_exposure_fields_must_be_positive_numbers(tmp_path):
    import scipy.io

    mosaic = np.ones((4, 6))
    for value, found in [
        (0.0, "0.0"),
        (np.array([0.5, 0.25]), r"a float64 array of shape \(1, 2\)"),
        ("0.5", "text '0.5'"),
    ]:
        scipy.io.savemat(tmp_path / "s.mat", dict(image=mosaic, shutter_speed=value, iterations=2.0))
        with pytest.raises(
            PeriscopeError, match=f"s.mat: expected 'shutter_speed' to be one positive number, found {found}"
        ):
            load_photo(tmp_path / "s.mat")
    scipy.io.savemat(tmp_path / "i.mat", dict(image=mosaic, shutter_speed=0.5, iterations=0.0))
    with pytest.raises(
        PeriscopeError, match="i.mat: expected 'iterations' to be one positive number, found 0.0"
    ):
        load_photo(tmp_path / "i.mat")


def test_mat_grayscale_image_is_not_a_mosaic_when_asked(tmp_path):
    """``mosaic=False`` reads a 2-D array as a grayscale image (a ground-truth scene), R = G = B."""
    import scipy.io

    truth = np.arange(20.0).reshape(4, 5) / 20
    scipy.io.savemat(tmp_path / "t.mat", dict(image=np.ones((6, 6)), ground_truth=truth))
    photo = load_photo(tmp_path / "t.mat", variable=("ground_truth",), mosaic=False, dtype=torch.float64)
    assert photo.meta["encoding"] == "float" and photo.meta["variable"] == "ground_truth"
    assert torch.equal(photo.image, torch.from_numpy(truth).expand(3, -1, -1))
    assert tuple(load_photo(tmp_path / "t.mat").image.shape) == (3, 3, 3)  # the photo: a mosaic


def test_mat_unusable_image_and_plain_hdf5_messages(tmp_path):
    import h5py
    import scipy.io

    rgb = np.ones((6, 5, 3))
    for value, found in [
        (rgb[None], r"a float64 array of shape \(1, 6, 5, 3\)"),
        (rgb[:1, :, 0], r"a float64 array of shape \(1, 5\)"),
        (rgb.astype(np.complex64), r"a complex array of shape \(6, 5, 3\)"),
        ({"a": rgb}, r"a struct array of shape \(1, 1\)"),
    ]:
        scipy.io.savemat(tmp_path / "m.mat", dict(image=value))
        with pytest.raises(
            PeriscopeError,
            match=f"m.mat: expected 'image' to be a real 2-D .* array of at least 2 x 2, found {found}$",
        ):
            load_photo(tmp_path / "m.mat")
    with h5py.File(tmp_path / "plain.mat", "w") as f:
        f["image"] = rgb
    with pytest.raises(PeriscopeError, match="plain.mat: not a MATLAB file but plain HDF5"):
        load_photo(tmp_path / "plain.mat")


# ---------------------------------------------------------------- renders
def _write_exr(path: Path, channels: dict, **header) -> Path:
    head = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage, **header}
    with OpenEXR.File(head, channels) as f:
        f.write(str(path))
    return path


def _write_pfm(path: Path, hwc: np.ndarray, little: bool = True, magic: bytes = b"PF") -> Path:
    h, w = hwc.shape[:2]
    rows = np.ascontiguousarray(hwc[::-1], dtype="<f4" if little else ">f4")  # PFM stores bottom row first
    path.write_bytes(b"%s\n%d %d\n%s\n" % (magic, w, h, b"-1.0" if little else b"1.0") + rows.tobytes())
    return path


def test_exr_channels_layers_and_refusals(tmp_path, gen):
    hwc = torch.rand(37, 31, 3, generator=gen).numpy()
    photo = load_photo(_write_exr(tmp_path / "rgb.exr", {"RGB": hwc}), dtype=torch.float64)
    assert torch.equal(photo.image, torch.from_numpy(hwc).permute(2, 0, 1).double())
    assert photo.meta["format"] == "exr" and photo.meta["channels"] == "RGB" and bool(photo.valid.all())
    assert photo.meta["data_window"] == [0, 0, 30, 36]
    half = {c: hwc[..., i].astype(np.float16) for i, c in enumerate("RGB")} | {
        "A": np.zeros((37, 31), np.float16)
    }
    photo = load_photo(_write_exr(tmp_path / "rgba.exr", half), dtype=torch.float64)  # alpha dropped
    assert photo.meta["channels"] == "RGBA" and tuple(photo.image.shape) == (3, 37, 31)
    assert float((photo.image - torch.from_numpy(hwc).permute(2, 0, 1)).abs().max()) < 1e-3  # half precision
    layers = {
        f"ViewLayer.{layer}.{c}": hwc[..., i] * (k + 1)
        for k, layer in enumerate(["Normal", "Combined"])
        for i, c in enumerate("RGB")
    }
    photo = load_photo(_write_exr(tmp_path / "blender.exr", layers), dtype=torch.float64)
    assert photo.meta["channels"] == "ViewLayer.Combined" and torch.equal(
        photo.image[0], torch.from_numpy(2 * hwc[..., 0]).double()
    )
    two = {f"{layer}.{c}": hwc[..., i] for layer in ["a", "b"] for i, c in enumerate("RGB")}
    with pytest.raises(
        PeriscopeError, match=r"two.exr: expected one RGB or RGBA layer .* found channels \['a', 'b'\]"
    ):
        load_photo(_write_exr(tmp_path / "two.exr", two))
    with pytest.raises(PeriscopeError, match=r"grey.exr: expected one RGB .* found channels \['Y'\]"):
        load_photo(_write_exr(tmp_path / "grey.exr", {"Y": hwc[..., 0]}))
    bad = hwc.copy()
    bad[3, 4, 1] = np.nan
    with pytest.raises(PeriscopeError, match="nan.exr: expected finite values, found 1 NaN"):
        load_photo(_write_exr(tmp_path / "nan.exr", {"RGB": bad}))
    (tmp_path / "junk.exr").write_bytes(b"garbage" * 10)
    with pytest.raises(PeriscopeError, match="junk.exr: cannot read the EXR file"):
        load_photo(tmp_path / "junk.exr")


def test_pfm_orientation_byte_order_and_refusals(tmp_path, gen):
    hwc = torch.rand(37, 31, 3, generator=gen).numpy().astype(np.float32)
    hwc[0] = 5.0  # the top row, stored last in the file
    for little in (True, False):
        photo = load_photo(_write_pfm(tmp_path / f"p{little}.pfm", hwc, little), dtype=torch.float64)
        assert torch.equal(photo.image, torch.from_numpy(hwc).permute(2, 0, 1).double())
        assert photo.meta["format"] == "pfm" and bool((photo.image[:, 0] == 5.0).all())
    with pytest.raises(PeriscopeError, match=r"grey.pfm: unsupported Portable Float Map, grayscale \('Pf'\)"):
        load_photo(_write_pfm(tmp_path / "grey.pfm", hwc, magic=b"Pf"))
    cut = tmp_path / "cut.pfm"
    cut.write_bytes(_write_pfm(tmp_path / "full.pfm", hwc).read_bytes()[:-8])
    with pytest.raises(
        PeriscopeError,
        match=r"cut.pfm: truncated Portable Float Map \(13756 bytes of pixels, expected 13764\)",
    ):
        load_photo(cut)
    (tmp_path / "junk.pfm").write_bytes(b"PF\nabc def\n")
    with pytest.raises(PeriscopeError, match="junk.pfm: not a Portable Float Map"):
        load_photo(tmp_path / "junk.pfm")


def test_negative_values_are_clipped_and_counted(tmp_path):
    arr = np.full((5, 7, 3), 0.5)
    arr[0, 0, 0], arr[2, 3, 1] = -0.1, -2.0
    f = _save_npy(tmp_path / "p.npy", arr)
    photo = load_photo(f, dtype=torch.float64, impulses=None)
    assert float(photo.image.min()) == 0.0 and photo.image[0, 0, 0] == 0.0 and photo.image[0, 0, 1] == 0.5
    assert photo.meta["negative_fraction"] == pytest.approx(2 / 105) and "impulses" not in photo.meta
    # by default both, each below all its neighbours, are impulses: repaired before the clip
    with pytest.warns(UserWarning, match=r"2 isolated pixel values \(1\.9 %\)"):
        photo = load_photo(f, dtype=torch.float64)
    assert bool((photo.image == 0.5).all()) and photo.meta["impulses"]["count"] == [1, 1, 0]
    assert photo.meta["negative_fraction"] == 0.0


def test_white_balance_and_camera_matrix(tmp_path):
    arr = np.broadcast_to(np.array([0.1, 0.2, 0.3]), (5, 7, 3)).copy()
    f = _save_npy(tmp_path / "p.npy", arr)
    wb = load_photo(f, white_balance=[2.0, 1.0, 0.5], dtype=torch.float64)
    np.testing.assert_allclose(wb.image[:, 2, 3].numpy(), [0.2, 0.2, 0.15])
    m = [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0, 2.0]]
    both = load_photo(f, white_balance=[2.0, 1.0, 0.5], camera_matrix=m, dtype=torch.float64)
    np.testing.assert_allclose(both.image[:, 2, 3].numpy(), [0.3, 0.2, 0.1])
    with pytest.raises(PeriscopeError, match=r"camera_matrix: expected shape \(3, 3\), got \(2, 3\)"):
        load_photo(f, camera_matrix=m[:2])
    with pytest.raises(PeriscopeError, match="white_balance: expected 3 positive gains"):
        load_photo(f, white_balance=[1.0, -1.0, 1.0])
    with pytest.raises(
        PeriscopeError, match=r"resolution: expected 2 positive integers \(H, W\), got \[0, 5\]"
    ):
        load_photo(f, resolution=[0, 5])


# ---------------------------------------------------------------- impulse pixels
def _wall(gen, n=160, sigma=0.004):
    """A wall photo (3, n, n) float64: a falloff, a soft penumbra, a sharp shadow step, a dark
    one-pixel line and a bright textured patch, white noise ``sigma`` times the level; and its
    noise-free version."""
    z, x = torch.meshgrid(*(torch.linspace(-1, 1, n, dtype=torch.float64),) * 2, indexing="ij")
    clean = 0.4 / (1 + 0.5 * (x**2 + z**2)) * (1 - 0.5 * torch.sigmoid((x - 0.2) / 0.05))
    clean = clean * torch.where((z > 0.3) & (x < -0.2), 0.3, 1.0)  # a hard-edged shadow
    clean[:, n // 4] *= 0.5  # a one-pixel dark line
    tex = torch.rand(n // 8, n // 8, generator=gen, dtype=torch.float64)  # rough texture, 20 %
    clean[n // 8 : n // 4, n // 8 : n // 4] *= 1 + 0.2 * tex
    clean = clean[None] * torch.tensor([1.0, 0.8, 0.6], dtype=torch.float64)[:, None, None]
    return clean + sigma * clean * torch.randn(clean.shape, generator=gen, dtype=torch.float64), clean


def test_impulses_are_found_and_repaired_and_nothing_else(gen):
    """Fireflies (every channel), hot and dead sites (one channel) on a wall photo with edges, a
    line, texture and noise: exactly those values are found, and each is replaced by its neighbours'
    mean (within the noise of the clean value); the photo without them, and its noise-free
    version, are left as they are. (On the 20 % texture a weak hot site is within the texture's
    own range and may be kept: no impulse is put there.)"""
    noisy, clean = _wall(gen)
    for image in (noisy, clean):
        fixed, hit = repair_impulses(image)
        assert int(hit.sum()) == 0 and torch.equal(fixed, image)
    spoiled, want = noisy.clone(), torch.zeros_like(noisy, dtype=torch.bool)
    lattice = [(2 + 4 * a, 2 + 4 * b) for a in range(40) for b in range(40)]  # none adjacent
    lattice = [(i, j) for i, j in lattice if not (18 <= i < 42 and 18 <= j < 42)]  # off the texture
    spots = torch.randperm(len(lattice), generator=gen)[:45]
    for k, idx in enumerate(spots.tolist()):
        i, j = lattice[idx]
        if k < 15:  # a firefly, 10-1000 times the level
            spoiled[:, i, j] += 10 ** (1 + 2 * k / 14) * clean[:, i, j]
            want[:, i, j] = True
        else:  # a hot site (+ 5-50 % of full scale) or a dead one, in one channel
            c = k % 3
            spoiled[c, i, j] = 0.0 if k % 2 else spoiled[c, i, j] + 0.05 * (k - 14) / 3
            want[c, i, j] = True
    fixed, hit = repair_impulses(spoiled)
    assert torch.equal(hit, want)
    ring = torch.ones(3, 1, 3, 3, dtype=torch.float64)
    ring[:, :, 1, 1] = 0
    around = torch.nn.functional.conv2d(clean[None], ring / 8, padding=1, groups=3)[0]
    err = ((fixed - around).abs() / around)[want]  # off the clean neighbours' mean (7 of them are used)
    assert float(err.median()) < 0.004 and float(err.max()) < 0.03  # the noise; at an edge, its 8th
    assert torch.equal(fixed[~want], spoiled[~want])

    def binned_off(image):  # binned 8 x 8, how far from the photo without impulses (of its mean)
        return float((bin_area(image, None, (20, 20))[0] - bin_area(noisy, None, (20, 20))[0]).abs().max())

    assert binned_off(fixed) < 5e-3 * float(noisy.mean()) and binned_off(spoiled) > 2 * float(noisy.mean())
    # an impulse next to an unusable pixel has fewer than 8 neighbours to judge by: kept
    valid = torch.ones(1, *noisy.shape[-2:], dtype=torch.bool)
    first = want.any(0).nonzero()[0]
    valid[0, first[0] + 1, first[1]] = False
    _, hit = repair_impulses(spoiled, valid)
    assert not bool(hit[:, first[0], first[1]].any()) and int(hit.sum()) == int(want.sum()) - int(
        want[:, first[0], first[1]].sum()
    )
    with pytest.raises(PeriscopeError, match=r"image: expected shape \(C, H, W\)"):
        repair_impulses(noisy[0])
    with pytest.raises(PeriscopeError, match="threshold"):
        repair_impulses(noisy, threshold=0.0)
    with pytest.raises(
        PeriscopeError, match=r"quantum: expected batch 1 or 3 \(the image's channels\), got 2"
    ):
        repair_impulses(noisy, quantum=torch.ones(2, *noisy.shape[-2:]))


def test_fireflies_splatted_over_a_reconstruction_filter_are_repaired(gen):
    """Fireflies as a renderer splats them (a Gaussian filter of 0.5 px: 62 % in the centre pixel,
    8 % in each edge neighbour) on the wall photo: the 3 x 3 block rule takes them out, binned to
    1.5 % of the photo without them at worst (unrepaired: 31 times the photo's level). (On a
    hard shadow edge a splat may keep 42 % of its energy, the edge's range hiding it, or its block
    take the mean level of both sides, 20 % off: none is put there.)"""
    noisy, clean = _wall(gen)
    r = torch.arange(-2, 3, dtype=torch.float64)
    kernel = torch.exp(-(r[:, None] ** 2 + r[None] ** 2) / 0.5)
    spikes = torch.zeros_like(noisy)
    for k, (i, j) in enumerate([(a, b) for a in range(6, 154, 12) for b in range(6, 154, 12)][::7]):
        edge = abs(i - 104) <= 4 or (i > 100 and abs(j - 64) <= 4)  # the hard shadow's edges
        if not (12 <= i < 48 and 12 <= j < 48) and not edge:  # off the texture and the hard edges
            spikes[:, i, j] = 10 ** (1 + 2 * (k % 5) / 4) * clean[:, i, j]
    splat = torch.nn.functional.conv2d(spikes[:, None], (kernel / kernel.sum())[None, None], padding=2)[:, 0]
    fixed, hit = repair_impulses(noisy + splat)

    def binned_off(image):
        return float((bin_area(image, None, (20, 20))[0] - bin_area(noisy, None, (20, 20))[0]).abs().max())

    # binned 8 x 8: 1.5 % of the mean at worst (a 1000-fold splat's last 0.2 %, a flattened block on
    # the falloff), against 31 times the mean unrepaired; of the splats' energy 0.2 % is left
    mean = float(noisy.mean())
    assert binned_off(fixed) < 0.02 * mean and binned_off(noisy + splat) > 20 * mean
    assert float((fixed - noisy).abs().sum() / splat.sum()) < 5e-3
    near = torch.nn.functional.max_pool2d((spikes > 0).double()[:, None], 9, 1, 4)[:, 0] > 0
    assert not bool((hit & ~near).any())  # nothing farther than 4 pixels from a splat's centre
    assert int(hit.sum()) <= 25 * int((spikes > 0).sum())  # at most two 3 x 3 blocks and a few pixels


def test_load_photo_repairs_impulses_and_reports_them(tmp_path, gen):
    noisy, clean = _wall(gen)
    spoiled = noisy.clone()
    spoiled[:, 50, 60] += 100 * clean[:, 50, 60]
    f = _save_npy(tmp_path / "p.npy", spoiled.permute(1, 2, 0).numpy())
    photo = load_photo(f, dtype=torch.float64)
    assert photo.meta["impulses"]["count"] == [1, 1, 1] and photo.meta["impulses"]["threshold"] == 8.0
    assert float((photo.image[:, 50, 60] / clean[:, 50, 60] - 1).abs().max()) < 0.02
    raw = load_photo(f, dtype=torch.float64, impulses=None)
    assert torch.equal(raw.image, spoiled) and "impulses" not in raw.meta
    many = noisy.clone()
    many[:, 2:-2:4, 2:-2:4] *= 50  # 1 in 16 pixels: far more than a sensor's defects
    with pytest.warns(UserWarning, match=r"4563 isolated pixel values \(5\.9 %\) .* replaced"):
        load_photo(_save_npy(tmp_path / "many.npy", many.permute(1, 2, 0).numpy()))
    with pytest.raises(PeriscopeError, match="impulses"):
        load_photo(f, impulses=-1.0)


def test_an_eight_bit_photos_codes_are_not_impulses(tmp_path):
    """An 8-bit sRGB photo of a smooth wall with noise below one code: its flat areas read one code
    apart, which is the data's step, not an impulse (1.9 % of the values were taken for impulses
    before the step counted); a hot site 60 codes up and a dead one are found, nothing else."""
    gen = np.random.default_rng(0)
    z, x = np.meshgrid(np.linspace(-1, 1, 300), np.linspace(-1, 1, 300), indexing="ij")
    lin = 0.18 / (1 + 0.5 * (x**2 + z**2)) * (1 + 0.002 * gen.standard_normal((300, 300)))
    code = np.rint(255 * np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * lin ** (1 / 2.4) - 0.055))
    img = np.repeat(code[..., None], 3, axis=2).astype(np.uint8)
    img[150, 150, 0] += 60
    img[100, 200, 1] = 0
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "p.png", img)
    with pytest.warns(UserWarning, match="8-bit"):
        photo = load_photo(tmp_path / "p.png", dtype=torch.float64)
    assert photo.meta["impulses"]["count"] == [1, 1, 0]
    assert len(photo.meta["warnings"]) == 1  # the 8-bit warning only


# ---------------------------------------------------------------- rectification and binning
def _homography(src, dst) -> np.ndarray:
    rows = []
    for (x, y), (u, v) in zip(src, dst, strict=True):
        rows += [[x, y, 1, 0, 0, 0, -u * x, -u * y, -u], [0, 0, 0, x, y, 1, -v * x, -v * y, -v]]
    return np.linalg.svd(np.asarray(rows))[2][-1].reshape(3, 3)


def _render_checkerboard(m: np.ndarray, shape, h, w, supersample=4) -> np.ndarray:
    """Pixel-averaged image of an h x w checkerboard (8-pixel squares) seen through homography
    ``m`` (photo pixel -> checkerboard pixel, integer = pixel centre); 0.05 outside it."""
    yy, xx = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    acc = np.zeros(shape)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    for dy in offsets:
        for dx in offsets:
            p = m @ np.stack([xx + dx, yy + dy, np.ones(shape)]).reshape(3, -1)
            u, v = (p[:2] / p[2]).reshape(2, *shape)
            inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
            acc += np.where(
                inside, 0.2 + 0.6 * ((np.floor((u + 0.5) / 8) + np.floor((v + 0.5) / 8)) % 2), 0.05
            )
    return acc / supersample**2


def test_rectification_recovers_a_warped_checkerboard(tmp_path):
    h, w = 40, 48
    grid_corners = [[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]]
    corners = [[10.3, 7.2], [60.1, 11.0], [57.4, 50.6], [6.2, 47.9]]
    photo = _render_checkerboard(_homography(corners, grid_corners), (59, 67), h, w)
    truth = _render_checkerboard(np.eye(3), (h, w), h, w)
    f = _save_npy(tmp_path / "p.npy", np.repeat(photo[:, :, None], 3, axis=2))
    out = load_photo(f, corners=corners, resolution=(h, w), dtype=torch.float64)
    assert out.meta["rectified_shape"] == [41, 51] and bool(out.valid.all())
    err = float(np.abs(out.image[1].numpy() - truth).mean())
    assert err < 0.07  # edge blur of bilinear sampling and 51 -> 48 binning; contrast is 0.6
    shifted = load_photo(f, corners=[[x + 2, y] for x, y in corners], resolution=(h, w), dtype=torch.float64)
    assert float(np.abs(shifted.image[1].numpy() - truth).mean()) > 2 * err


def test_rectification_identity_and_validity(gen):
    img = torch.rand(3, 9, 13, generator=gen, dtype=torch.float64)
    full = [[-0.5, -0.5], [12.5, -0.5], [12.5, 8.5], [-0.5, 8.5]]
    out, valid = rectify(img, None, full)
    torch.testing.assert_close(out, img, rtol=0, atol=1e-12)
    assert bool(valid.all())
    mask = torch.ones(1, 9, 13, dtype=torch.bool)
    mask[0, 4, 6] = False
    _, valid = rectify(img, mask, full)
    assert torch.equal(valid, mask)
    _, valid = rectify(
        img, None, [[-3.5, -0.5], [12.5, -0.5], [12.5, 8.5], [-3.5, 8.5]]
    )  # beyond the left edge
    assert not bool(valid[0, :, 0].any()) and bool(valid[0, :, -1].all())
    with pytest.raises(PeriscopeError, match="corners: expected a convex quadrilateral ordered top-left"):
        rectify(img, None, [full[0], full[3], full[2], full[1]])


def test_binning_preserves_the_mean(gen):
    img = torch.rand(3, 37, 31, generator=gen, dtype=torch.float64)
    for res in [(5, 7), (37, 1), (12, 31)]:
        out, valid = bin_area(img, None, res)
        assert tuple(out.shape) == (3, *res) and bool(valid.all())
        torch.testing.assert_close(out.mean(dim=(1, 2)), img.mean(dim=(1, 2)), rtol=1e-12, atol=0)
    pooled, _ = bin_area(img[:, :36, :30], None, (12, 10))
    torch.testing.assert_close(
        pooled, torch.nn.functional.avg_pool2d(img[:, :36, :30], 3), rtol=1e-12, atol=0
    )
    with pytest.raises(
        PeriscopeError,
        match=r"resolution: expected 2 positive integers \(H, W\) at most the photo's size \(37, 31\), got",
    ):
        bin_area(img, None, (38, 31))


def test_binning_averages_valid_pixels_only():
    img = torch.arange(36, dtype=torch.float64).reshape(1, 6, 6)
    valid = torch.ones(1, 6, 6, dtype=torch.bool)
    valid[0, 1, 1] = False
    out, v = bin_area(img, valid, (2, 2))
    assert v.tolist() == [[[False, True], [True, True]]]
    assert float(out[0, 0, 0]) == pytest.approx(float(img[0, :3, :3].sum() - img[0, 1, 1]) / 8)
    assert float(out[0, 1, 1]) == pytest.approx(float(img[0, 3:, 3:].mean()))
    dead = torch.zeros(1, 6, 6, dtype=torch.bool)
    out, v = bin_area(img, dead, (2, 2))
    assert not bool(v.any()) and float(out[0, 1, 1]) == pytest.approx(float(img[0, 3:, 3:].mean()))


def test_corners_outside_the_photo_leave_no_valid_pixel(tmp_path):
    f = _save_npy(tmp_path / "p.npy", np.ones((9, 11, 3)))
    with pytest.raises(PeriscopeError, match="p.npy: no valid pixel left after rectification and binning"):
        load_photo(f, corners=[[100, 100], [110, 100], [110, 110], [100, 110]])


def test_fov_mostly_outside_the_photo_warns_and_far_corners_are_refused(tmp_path):
    f = _save_npy(tmp_path / "p.npy", np.ones((20, 20, 3)))
    with pytest.warns(
        UserWarning, match=r"p.npy: only 40.1% of the rectified FOV lies inside the 20 x 20 photo"
    ):
        photo = load_photo(f, corners=[[0, 0], [30, 0], [30, 30], [0, 30]])
    assert photo.meta["inside_fraction"] == pytest.approx((19 / 30) ** 2) == photo.meta["valid_fraction"]
    with pytest.warns(UserWarning, match=r"only 40.1% of the rectified FOV .* \(warned below 50%\)"):
        rectify(torch.ones(3, 20, 20), None, [[0, 0], [30, 0], [30, 30], [0, 30]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_photo(f, corners=[[0, 0], [19, 0], [19, 19], [0, 19]]).meta["inside_fraction"] == 1.0
    with pytest.raises(
        PeriscopeError,
        match=r"corners: an edge of the FOV is 1e\+07 pixels long, more than twice the photo's longer "
        r"side \(20\)",
    ):
        load_photo(f, corners=[[0, 0], [1e7, 0], [1e7, 1e7], [0, 1e7]])


def test_a_photo_whose_aspect_ratio_is_not_the_fovs_warns(tmp_path):
    f = _save_npy(tmp_path / "p.npy", np.ones((40, 60, 3)))
    with pytest.warns(
        UserWarning,
        match=r"p.npy: binning the 40 x 60 photo to 10 x 10 changes its aspect ratio by a factor 1.5 "
        r"\(warned above 1.05\).*give corners",
    ):
        load_photo(f, resolution=(10, 10))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_photo(f, resolution=(10, 15))
        load_photo(f, resolution=(21, 30))  # within 5 %
        load_photo(f, resolution=(10, 10), corners=[[0, 0], [39, 0], [39, 39], [0, 39]])  # the FOV chosen
    # with the FOV's own aspect ratio (m / m), the photo is compared with it, not with the binning:
    # a 3:2 photo of a 3:2 FOV binned to square cells is right, a 3:2 photo of a square FOV is not
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_photo(f, resolution=(10, 10), fov_aspect=0.6 / 0.4)
    with pytest.warns(
        UserWarning,
        match=r"p.npy: the whole 40 x 60 photo \(width / height 1.5\) is taken as the wall's FOV, whose "
        r"width / height is 1 \(wall.x and wall.z spans\), a factor 1.5 apart",
    ):
        load_photo(f, resolution=(10, 15), fov_aspect=1.0)


def test_frames_must_have_the_photos_native_size(tmp_path):
    """An ambient or flat frame of another native size is refused even when binning would match."""
    photo = load_photo(_save_npy(tmp_path / "p.npy", np.ones((12, 12, 3))), resolution=(5, 5))
    small = load_photo(_save_npy(tmp_path / "a.npy", np.ones((10, 10, 3))), resolution=(5, 5))
    with pytest.raises(
        PeriscopeError,
        match=r"photo.ambient a.npy: native size 10 x 10 differs from the photo's 12 x 12 \(.*p.npy\)",
    ):
        check_frame(photo, small, "photo.ambient a.npy")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_frame(photo, load_photo(tmp_path / "p.npy", resolution=(5, 5)), "photo.flat")
    import tifffile  # a 16-bit TIFF frame for a float array photo: units unknown, warned

    tifffile.imwrite(tmp_path / "a.tif", np.full((12, 12, 3), 1000, np.uint16))
    with pytest.warns(UserWarning, match="photo.ambient a.tif: a tiff/linear16 file for a npy/float photo"):
        check_frame(photo, load_photo(tmp_path / "a.tif", resolution=(5, 5)), "photo.ambient a.tif")


def test_subtract_ambient_frame():
    gen = torch.Generator().manual_seed(0)
    signal = torch.rand(3, 8, 9, generator=gen)
    frame = 2 * torch.rand(3, 8, 9, generator=gen)
    out, sbr = subtract_ambient(signal + frame, frame)
    torch.testing.assert_close(out, signal, rtol=0, atol=1e-6)
    assert abs(sbr - float(signal.double().mean() / frame.double().mean())) < 1e-6
    with pytest.raises(PeriscopeError, match=r"dark.npy: expected shape \(3, 8, 9\)"):
        subtract_ambient(signal, frame[:, :4], "dark.npy")
    with pytest.raises(PeriscopeError, match="as bright as the photo .* swapped"):
        subtract_ambient(frame, signal + frame)
    with pytest.raises(PeriscopeError, match="ambient frame: expected finite values"):
        subtract_ambient(signal, torch.full_like(frame, float("nan")))


def test_flat_field_divides_out_the_relative_response():
    """The photo of a vignetted camera divided by its flat (any overall brightness) is the light on
    the wall, in the photo's units; a dark corner of the flat becomes invalid; bad flats are named."""
    gen = torch.Generator().manual_seed(0)
    wall = torch.rand(3, 8, 9, generator=gen)
    zz, xx = torch.meshgrid(torch.linspace(-1, 1, 8), torch.linspace(-1, 1, 9), indexing="ij")
    response = 1 - 0.2 * (xx**2 + zz**2)  # 0.6 in the corners
    flat = 7.0 * response.expand(3, -1, -1).clone()
    out, valid, info = flat_field(wall * response, flat)
    mean = float(response.mean())
    torch.testing.assert_close(out, wall * mean, rtol=1e-5, atol=1e-6)
    assert bool(valid.all()) and info["invalidated_fraction"] == 0
    lo, hi = float(response.min()) / mean, float(response.max()) / mean
    assert abs(info["gain_min"][0] - lo) < 1e-5 and abs(info["gain_max"][0] - hi) < 1e-5
    flat[:, 0, 0] = 0.0  # dust, or beyond the lens's image circle
    out, valid, info = flat_field(wall * response, flat)
    assert not bool(valid[0, 0, 0]) and int((~valid).sum()) == 1 and float(out[:, 0, 0].abs().max()) == 0
    with pytest.raises(PeriscopeError, match=r"flat.npy: expected shape \(3, 8, 9\)"):
        flat_field(wall, flat[:, :4], name="flat.npy")
    with pytest.raises(PeriscopeError, match="flat frame: a channel holds no light"):
        flat_field(wall, torch.zeros_like(flat))
    with pytest.raises(PeriscopeError, match="flat frame: expected finite values"):
        flat_field(wall, torch.full_like(flat, float("inf")))
