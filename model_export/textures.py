"""Image textures, materials and photo backgrounds for the v2 synthetic scenes.

The v2 objects are UV-mapped with an image texture and carry a PBR metallic-roughness material.
:func:`sample_appearance` draws one object's look in three classes, so that the refiner sees the
textureless surfaces real parts have as often as patterned ones:

``textured`` (47 %)
    an image with fine detail from one of :data:`TEXTURE_FAMILIES`:

    * ``noise``: fractal value noise (octaves of bicubically upsampled random grids) mapped through
      a random 2-4 colour palette;
    * ``wood``: growth rings, i.e. the distance to a log's axis slightly tilted against the plank's
      surface (straight grain to cathedral arches), perturbed by noise, with fine grain streaks;
    * ``marble``: veins, the zeros of ``sin(x + turbulence)``, over a cloudy base;
    * ``fabric``: a plain or twill weave of two perpendicular thread sets with rounded threads and
      per-thread tone;
    * ``stripes``: sharp bands of 2-4 colours, random widths, period and angle;
    * ``checks``: checkerboards and plaids of random periods, angle and colours;
    * ``label``: a printed label: plain or gradient paper, lines of random words in 1-3 TrueType
      fonts (DejaVu from the Debian package ``fonts-dejavu-core``; Liberation 2 as well where
      ``fonts-liberation2`` is installed), a few logo shapes and a border;
    * ``photo``: a crop of a real photograph (below).

``weak`` (33 %)
    family ``gradient``: a smooth low-contrast colour gradient with 1-3 soft blobs, no fine detail.

``flat`` (20 %)
    family ``flat``: one colour everywhere.

Held-out split: the families in :data:`HELD_OUT_TEXTURE_FAMILIES` (marble) are never drawn for
training (``held_out=False``); the benchmark (``held_out=True``) gives them a third of its textured
objects, so it measures how the refiner copes with patterns it has not seen.  The photographs are
split the same way: sorted by name, every third one is held out, for both the ``photo`` texture
family and :func:`photo_background`.

Photographs are the images bundled inside the scikit-image wheel (``skimage.data``; only the ones
shipped in the wheel, never the ones it would download) and matplotlib's ``grace_hopper.jpg``
sample.  They are read on first use and kept in memory.

Everything is a function of the generator's state: the same seed gives byte-identical images
(label text depends on the font files, so on which Debian font packages are installed).
"""

from __future__ import annotations

import colorsys
import functools
import string
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

TEXTURE_FAMILIES: tuple[str, ...] = ("noise", "wood", "marble", "fabric", "stripes", "checks", "label", "photo")
HELD_OUT_TEXTURE_FAMILIES: tuple[str, ...] = ("marble",)
TRAIN_TEXTURE_FAMILIES: tuple[str, ...] = tuple(f for f in TEXTURE_FAMILIES if f not in HELD_OUT_TEXTURE_FAMILIES)
WEAK_FAMILY = "gradient"
FLAT_FAMILY = "flat"

APPEARANCE_CLASSES = ("textured", "weak", "flat")
APPEARANCE_CLASS_PROBABILITIES = (0.47, 0.33, 0.20)
# Share of the benchmark's textured objects drawn from the held-out families.
HELD_OUT_FAMILY_SHARE = 1 / 3

# (kind, probability, metallic range, roughness range) of the PBR materials.
MATERIAL_KINDS = (
    ("matte", 0.40, (0.0, 0.0), (0.7, 1.0)),
    ("glossy", 0.35, (0.0, 0.0), (0.15, 0.4)),
    ("metallic", 0.25, (0.6, 1.0), (0.2, 0.5)),
)

DEJAVU_FONT_DIR = Path("/usr/share/fonts/truetype/dejavu")  # Debian package fonts-dejavu-core (required)
LIBERATION_FONT_DIR = Path("/usr/share/fonts/truetype/liberation2")  # fonts-liberation2 (used if present)
LABEL_ALPHABET = string.ascii_letters + string.digits
# Least luminance difference (0-255) between a pattern's darkest and lightest colours, and between
# label ink and paper.
MIN_PATTERN_CONTRAST = 50.0
MIN_INK_CONTRAST = 90.0


@dataclass(frozen=True, eq=False)  # eq=False: identity comparison; comparing images element-wise is ambiguous
class Appearance:
    """One object's look: its texture image and its PBR material."""

    cls: str  # one of APPEARANCE_CLASSES
    family: str  # a TEXTURE_FAMILIES entry ("textured"), WEAK_FAMILY ("weak") or FLAT_FAMILY ("flat")
    image: np.ndarray = field(repr=False)  # (size, size, 3) uint8 RGB texture
    metallic: float  # 0..1
    roughness: float  # 0..1


# ----------------------------------------------------------------------------- public API


def sample_appearance(rng: np.random.Generator, held_out: bool, size: int = 512) -> Appearance:
    """One object's look: class, texture image and material.  ``held_out=False`` (training) never
    draws a held-out family or photo; ``held_out=True`` (benchmark) draws them for a third of its
    textured objects and only held-out photos."""
    cls = APPEARANCE_CLASSES[int(rng.choice(len(APPEARANCE_CLASSES), p=APPEARANCE_CLASS_PROBABILITIES))]
    if cls == "textured":
        family = _sample_texture_family(rng, held_out)
    else:
        family = WEAK_FAMILY if cls == "weak" else FLAT_FAMILY
    image = make_texture(rng, family, size, held_out=held_out)
    metallic, roughness = _sample_material(rng)
    return Appearance(cls=cls, family=family, image=image, metallic=metallic, roughness=roughness)


def make_texture(rng: np.random.Generator, family: str, size: int = 512, *, held_out: bool = False) -> np.ndarray:
    """A ``(size, size, 3)`` uint8 RGB texture of ``family`` (a :data:`TEXTURE_FAMILIES` entry,
    :data:`WEAK_FAMILY` or :data:`FLAT_FAMILY`).  ``held_out`` only matters for ``photo``: it picks
    the photo set."""
    if family == "photo":
        return _photo_texture(rng, size, held_out)
    generator = _FAMILY_GENERATORS.get(family)
    if generator is None:
        raise ValueError(f"unknown texture family {family!r}; expected one of "
                         f"{TEXTURE_FAMILIES + (WEAK_FAMILY, FLAT_FAMILY)}")
    return generator(rng, size)


def photo_background(rng: np.random.Generator, width: int, height: int, held_out: bool) -> np.ndarray:
    """A ``(height, width, 3)`` uint8 RGB background: a random crop (30-100 % of the largest window
    of the image's aspect), rescale, flip and colour jitter of a training or held-out photo."""
    photo = _pick_photo(rng, held_out)
    crop = _random_crop(rng, photo, width / height, min_scale=0.3)
    return _jitter_colours(rng, _random_flip(rng, _resize(crop, width, height)))


def photo_names(held_out: bool) -> tuple[str, ...]:
    """The names of the training or held-out photographs (disjoint sets)."""
    return HELD_OUT_PHOTOS if held_out else TRAIN_PHOTOS


# ----------------------------------------------------------------------------- sampling helpers


def _sample_texture_family(rng: np.random.Generator, held_out: bool) -> str:
    if held_out and rng.random() < HELD_OUT_FAMILY_SHARE:
        return HELD_OUT_TEXTURE_FAMILIES[int(rng.integers(len(HELD_OUT_TEXTURE_FAMILIES)))]
    return TRAIN_TEXTURE_FAMILIES[int(rng.integers(len(TRAIN_TEXTURE_FAMILIES)))]


def _sample_material(rng: np.random.Generator) -> tuple[float, float]:
    """(metallic, roughness) of a matte, glossy or metallic surface."""
    kind = int(rng.choice(len(MATERIAL_KINDS), p=[k[1] for k in MATERIAL_KINDS]))
    _, _, metallic_range, roughness_range = MATERIAL_KINDS[kind]
    return float(rng.uniform(*metallic_range)), float(rng.uniform(*roughness_range))


def _random_colour(rng: np.random.Generator, value: tuple[float, float] = (0.1, 1.0),
                   saturation: tuple[float, float] = (0.0, 1.0), hue: tuple[float, float] = (0.0, 1.0)) -> np.ndarray:
    """An RGB colour (float32, 0-255) drawn in HSV, where ranges of lightness and colourfulness are
    easy to say."""
    h, s, v = rng.uniform(*hue) % 1.0, rng.uniform(*saturation), rng.uniform(*value)
    return np.array(colorsys.hsv_to_rgb(h, s, v), dtype=np.float32) * 255


def _luminance(colour: np.ndarray) -> float:
    return float(np.dot(colour, (0.299, 0.587, 0.114)))


def _colour_against(rng: np.random.Generator, other_luminance: float, gap: float, **ranges) -> np.ndarray:
    """A random colour at least ``gap`` (0-255) lighter or darker than ``other_luminance``: hue and
    value alone do not say how light a colour looks (a full blue is darker than a dim yellow)."""
    for _ in range(32):
        colour = _random_colour(rng, **ranges)
        if abs(_luminance(colour) - other_luminance) >= gap:
            return colour
    return np.full(3, 0.0 if other_luminance > 127.5 else 255.0, np.float32)  # black or white always reads


def _contrasting_colours(rng: np.random.Generator, count: int, gap: float = MIN_PATTERN_CONTRAST) -> np.ndarray:
    """``count`` random colours, the first and the last ``gap`` apart in luminance, so that the
    pattern does not read as a weak texture."""
    first = _random_colour(rng)
    middle = [_random_colour(rng) for _ in range(count - 2)]
    last = _colour_against(rng, _luminance(first), gap)
    return np.stack([first, *middle, last])


# ----------------------------------------------------------------------------- field helpers


def _pixel_axes(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates as a row (1, size) and a column (size, 1): broadcasting them keeps
    full-size coordinate grids out of memory."""
    axis = np.arange(size, dtype=np.float32) + 0.5
    return axis[None, :], axis[:, None]


def _rotated_axis(size: int, angle: float) -> np.ndarray:
    """Each pixel's coordinate (in pixels) along the direction ``angle``."""
    x, y = _pixel_axes(size)
    return x * np.float32(np.cos(angle)) + y * np.float32(np.sin(angle))


def _value_noise(rng: np.random.Generator, size: int, cells_x: int, cells_y: int | None = None) -> np.ndarray:
    """A smooth random field in about [0, 1]: a grid of uniform values, bicubically upsampled."""
    grid = rng.random((cells_y or cells_x, cells_x), dtype=np.float32)
    return cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)


def _fractal_noise(rng: np.random.Generator, size: int, base_cells: int, octaves: int, persistence: float,
                   turbulent: bool = False) -> np.ndarray:
    """Octaves of value noise, each twice as fine and ``persistence`` times as strong as the last;
    ``turbulent`` folds each octave (|2n - 1|), which gives the creases marble veins follow."""
    total = np.zeros((size, size), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = min(base_cells * 2**octave, max(size // 2, 2))
        layer = _value_noise(rng, size, cells)
        if turbulent:
            layer = np.abs(2 * layer - 1)
        cv2.scaleAdd(layer, amplitude, total, dst=total)
        amplitude *= persistence
    return total


def _normalise(field_: np.ndarray) -> np.ndarray:
    """Min-max to [0, 1]."""
    low, high = float(field_.min()), float(field_.max())
    return (field_ - low) * np.float32(1.0 / max(high - low, 1e-6))


def _standardise(field_: np.ndarray, spread: float) -> np.ndarray:
    """To [0, 1] by mean and standard deviation (``spread`` std across the range, clipped): sums of
    octaves pile up in the middle, and this spreads them over the whole palette."""
    mean, std = cv2.meanStdDev(field_)
    scaled = (field_ - np.float32(mean[0, 0])) * np.float32(1.0 / (spread * max(float(std[0, 0]), 1e-6))) + 0.5
    return np.clip(scaled, 0.0, 1.0, out=scaled)


def _indexed_image(colours: np.ndarray, index: np.ndarray) -> np.ndarray:
    """An RGB image from a colour table (up to 256 rows, 0-255) and a 2-D index into it, through
    cv2.LUT: several times faster than numpy's fancy indexing at 512x512."""
    table = np.zeros((256, 1, 3), np.uint8)
    table[:len(colours), 0] = _to_uint8(np.asarray(colours, np.float32))
    index = index.astype(np.uint8, copy=False)
    return cv2.LUT(cv2.merge([index, index, index]), table)


def _palette_image(t: np.ndarray, colours: np.ndarray, positions: np.ndarray | None = None) -> np.ndarray:
    """Maps ``t`` in [0, 1] through a piecewise-linear palette (``colours`` at ``positions``,
    evenly spaced by default), via a 256-entry lookup table."""
    if positions is None:
        positions = np.linspace(0.0, 1.0, len(colours))
    levels = np.linspace(0.0, 1.0, 256)
    table = np.stack([np.interp(levels, positions, colours[:, c]) for c in range(3)], axis=1)
    return _indexed_image(table, cv2.convertScaleAbs(t, alpha=255.0))  # rounds and saturates t * 255


def _to_uint8(image: np.ndarray) -> np.ndarray:
    """Rounds and saturates to uint8 (np.clip is several times slower at 512x512x3)."""
    return cv2.convertScaleAbs(np.maximum(image, 0)).reshape(np.shape(image))


def _fraction(values: np.ndarray) -> np.ndarray:
    """``values % 1`` (in [0, 1) for either sign), without numpy's slow float remainder."""
    return values - np.floor(values)


def _random_transpose(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Swaps the image's axes half of the time, for patterns built along one axis."""
    return np.ascontiguousarray(image.transpose(1, 0, 2)) if rng.random() < 0.5 else image


def _antialias(image: np.ndarray) -> np.ndarray:
    """A slight blur: hard-edged patterns computed per pixel alias, printed ones do not."""
    return cv2.GaussianBlur(image, (3, 3), 0.6)


# ----------------------------------------------------------------------------- families


def _noise_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Fractal value noise through a palette of 2-4 colours at random positions."""
    # Octaves from a few cells up to features of about 4 pixels: the fine ones carry the detail.
    base_cells = int(rng.integers(2, 9))
    octaves = max(1, int(np.ceil(np.log2(size / 4 / base_cells))) + 1)
    field_ = _fractal_noise(rng, size, base_cells, octaves, persistence=float(rng.uniform(0.55, 0.8)))
    colour_count = int(rng.integers(2, 5))
    positions = np.concatenate([[0.0], np.sort(rng.uniform(0.0, 1.0, colour_count - 2)), [1.0]])
    return _palette_image(_standardise(field_, spread=3.5), _contrasting_colours(rng, colour_count), positions)


def _wood_colours(rng: np.random.Generator) -> np.ndarray:
    """Early wood (light) and late wood (dark): mostly a natural brown to orange, sometimes a stain
    of any hue."""
    hue = (0.03, 0.12) if rng.random() < 0.85 else (0.0, 1.0)
    light = _random_colour(rng, value=(0.5, 0.95), saturation=(0.2, 0.65), hue=hue)
    dark = light * np.float32(rng.uniform(0.35, 0.7))
    return np.stack([light, dark])


def _wood_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    x, y = _pixel_axes(size)
    x, y = x / size, y / size
    # The log's axis runs along y at depth d below the plank's surface; a tilt of the axis against
    # the surface makes d change along y and turns straight grain into cathedral arches.
    centre_x = np.float32(rng.uniform(-0.5, 1.5))
    depth = np.float32(rng.uniform(0.0, 0.8)) + np.float32(rng.uniform(-0.6, 0.6)) * y
    radius = np.sqrt((x - centre_x) ** 2 + depth**2)
    radius = radius + np.float32(rng.uniform(0.005, 0.03)) * _fractal_noise(rng, size, 3, 4, 0.5)
    rings = _fraction(radius * np.float32(rng.uniform(10, 40)))
    # Early wood grows light and fast, late wood dark and narrow: a skewed ring profile.
    ring_tone = cv2.pow(rings, float(rng.uniform(2.0, 6.0)))
    streaks = _value_noise(rng, size, cells_x=int(rng.integers(100, 220)), cells_y=int(rng.integers(4, 12)))
    tone = ring_tone * np.float32(rng.uniform(0.5, 0.9)) + (streaks - 0.5) * np.float32(rng.uniform(0.2, 0.45))
    tone = np.clip(tone + 0.15, 0.0, 1.0)
    return _random_transpose(rng, _palette_image(tone, _wood_colours(rng)))


def _marble_colours(rng: np.random.Generator) -> np.ndarray:
    """A base stone colour, a cloudier variant of it and a contrasting vein colour."""
    base = _random_colour(rng, value=(0.15, 1.0), saturation=(0.0, 0.35))
    cloud = np.clip(base * np.float32(rng.uniform(0.8, 1.15)), 0, 255)
    vein = _colour_against(rng, _luminance(base), MIN_PATTERN_CONTRAST, saturation=(0.0, 0.5))
    return np.stack([base, cloud, vein])


def _marble_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    along = _rotated_axis(size, float(rng.uniform(0, np.pi))) / size
    turbulence = _fractal_noise(rng, size, base_cells=int(rng.integers(2, 5)), octaves=6,
                                persistence=float(rng.uniform(0.5, 0.65)), turbulent=True)
    phase = along * np.float32(2 * np.pi * rng.uniform(1.5, 6.0)) + turbulence * np.float32(rng.uniform(1.5, 5.0))
    # Veins sit where the sine crosses zero; a high power keeps them thin.
    veins = cv2.pow(1.0 - np.abs(np.sin(phase)), float(rng.uniform(3.0, 10.0)))
    cloud = _fractal_noise(rng, size, 4, 5, 0.6)
    tone = np.clip(0.5 * _normalise(cloud) * np.float32(rng.uniform(0.4, 1.0)) + veins, 0.0, 1.0)
    return _palette_image(tone, _marble_colours(rng), positions=np.array([0.0, 0.5, 1.0]))


def _weave_pattern(rng: np.random.Generator) -> tuple[int, int]:
    """(repeat, threads over) of a plain weave (2, 1) or a twill (3-4, 1-2)."""
    return [(2, 1), (3, 1), (3, 2), (4, 2), (4, 1)][int(rng.integers(5))]


def _thread_profile(offset: np.ndarray) -> np.ndarray:
    """Brightness across a round thread, ``offset`` in [0, 1) across its width."""
    return np.float32(0.55) + np.float32(0.45) * np.sqrt(np.sin(np.float32(np.pi) * offset))


def _fabric_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Warp threads (along y) and weft threads (along x) crossing over and under in the weave's
    pattern; each shaded as a round thread that dips where it passes under the other set."""
    pitch = float(rng.uniform(3.0, 10.0))  # thread width in pixels
    x, y = _pixel_axes(size)
    column, row = np.floor(x / pitch).astype(np.int32), np.floor(y / pitch).astype(np.int32)
    across_x, across_y = _fraction(x / pitch), _fraction(y / pitch)
    repeat, over = _weave_pattern(rng)
    warp_on_top = ((column + row) % repeat < over).astype(np.float32)  # twill lines step one thread per row
    # Threads vary a little in tone, one value per thread.
    thread_count = int(size / pitch) + 2
    warp_tone = 1 + rng.normal(0, 0.06, thread_count).astype(np.float32)[column]
    weft_tone = 1 + rng.normal(0, 0.06, thread_count).astype(np.float32)[row]
    warp_shade = _thread_profile(across_x) * warp_tone * (0.85 + 0.15 * np.sin(np.float32(np.pi) * across_y))
    weft_shade = _thread_profile(across_y) * weft_tone * (0.85 + 0.15 * np.sin(np.float32(np.pi) * across_x))
    fuzz = (_value_noise(rng, size, size // 4) - 0.5) * np.float32(0.12)
    shade = weft_shade + warp_on_top * (warp_shade - weft_shade) + fuzz
    warp_colour = _random_colour(rng, value=(0.2, 1.0))
    weft_colour = (_random_colour(rng, value=(0.2, 1.0)) if rng.random() < 0.35
                   else np.clip(warp_colour * np.float32(rng.uniform(0.7, 1.2)), 0, 255))
    # Per channel, then merged: numpy's 3-channel where/broadcasts cost several times more.
    channels = [shade * (weft_colour[c] + warp_on_top * (warp_colour[c] - weft_colour[c])) for c in range(3)]
    return _random_transpose(rng, _to_uint8(cv2.merge(channels)))


def _band_lookup(rng: np.random.Generator, colour_count: int, period: float) -> tuple[np.ndarray, float]:
    """A stripe sequence as a lookup from a quarter-pixel phase to a colour index: 2-6 bands of
    random widths cycling over ``colour_count`` colours.  Returns (lookup, quarter pixels per period)."""
    band_count = max(colour_count, int(rng.integers(2, 7)))
    widths = rng.uniform(0.3, 1.0, band_count)
    bounds = np.cumsum(widths / widths.sum())
    steps = max(round(period * 4), band_count)
    lookup = np.searchsorted(bounds, (np.arange(steps) + 0.5) / steps).astype(np.int32) % colour_count
    return lookup, float(steps)


def _stripe_indices(rng: np.random.Generator, size: int, angle: float, colour_count: int,
                    period: float) -> np.ndarray:
    """Each pixel's colour index (uint8) in a stripe sequence of ``period`` pixels at ``angle``."""
    lookup, steps = _band_lookup(rng, colour_count, period)
    phase = _fraction(_rotated_axis(size, angle) * np.float32(4 / steps) + np.float32(rng.random())) * np.float32(steps)
    return lookup.astype(np.uint8)[np.minimum(phase.astype(np.int32), len(lookup) - 1)]


def _stripes_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    colours = _contrasting_colours(rng, int(rng.integers(2, 5)))
    period = float(rng.uniform(0.02, 0.15)) * size
    indices = _stripe_indices(rng, size, float(rng.uniform(0, np.pi)), len(colours), period)
    return _antialias(_indexed_image(colours, indices))


def _checkerboard(rng: np.random.Generator, size: int, angle: float) -> np.ndarray:
    period_u = float(rng.uniform(0.015, 0.08)) * size
    period_v = period_u if rng.random() < 0.7 else float(rng.uniform(0.015, 0.08)) * size
    u, v = _rotated_axis(size, angle), _rotated_axis(size, angle + np.pi / 2)
    parity = (np.floor(u / np.float32(period_u)) + np.floor(v / np.float32(period_v))).astype(np.int32) & 1
    return _indexed_image(_contrasting_colours(rng, 2), parity)


def _plaid(rng: np.random.Generator, size: int, angle: float) -> np.ndarray:
    """Two perpendicular stripe sequences of shared colours, averaged where they cross (as in a
    tartan, where each crossing mixes a warp and a weft colour)."""
    colours = _contrasting_colours(rng, int(rng.integers(2, 5)))
    period = float(rng.uniform(0.04, 0.2)) * size
    along_u = _stripe_indices(rng, size, angle, len(colours), period)
    along_v = _stripe_indices(rng, size, angle + np.pi / 2, len(colours), period)
    crossings = (colours[:, None] + colours[None, :]).reshape(-1, 3) / 2  # row u * count + v
    return _indexed_image(crossings, along_u * np.uint8(len(colours)) + along_v)


def _checks_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    angle = 0.0 if rng.random() < 0.4 else float(rng.uniform(0, np.pi / 2))
    pattern = _checkerboard if rng.random() < 0.5 else _plaid
    return _antialias(pattern(rng, size, angle))


def _gradient_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A weakly textured surface: a low-contrast linear gradient and 1-3 soft blobs, computed on a
    coarse grid and upsampled (nothing finer than a tenth of the image)."""
    coarse = 32
    base = _random_colour(rng, value=(0.15, 0.95))
    along = _rotated_axis(coarse, float(rng.uniform(0, 2 * np.pi))) / coarse
    ramp = (along - along.min()) / max(float(along.max() - along.min()), 1e-6)
    image = base + ramp[..., None] * rng.normal(0, 18, 3).astype(np.float32)
    x, y = _pixel_axes(coarse)
    for _ in range(int(rng.integers(1, 4))):
        centre = rng.uniform(0, coarse, 2).astype(np.float32)
        radius = np.float32(rng.uniform(0.15, 0.45) * coarse)
        blob = np.exp(-((x - centre[0]) ** 2 + (y - centre[1]) ** 2) / (2 * radius**2))
        image = image + blob[..., None] * rng.normal(0, 14, 3).astype(np.float32)
    return _to_uint8(cv2.resize(image, (size, size), interpolation=cv2.INTER_CUBIC))


def _flat_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    return np.full((size, size, 3), _to_uint8(_random_colour(rng)), dtype=np.uint8)


# ----------------------------------------------------------------------------- labels


@functools.lru_cache(maxsize=4)
def _font_files(dejavu_dir: Path, liberation_dir: Path) -> tuple[Path, ...]:
    """The TrueType fonts for labels, sorted (so a seed picks the same font on every run)."""
    dejavu = sorted(dejavu_dir.glob("*.ttf")) if dejavu_dir.is_dir() else []
    if not dejavu:
        raise RuntimeError(f"label textures need the DejaVu fonts in {dejavu_dir}: "
                           "install the Debian package fonts-dejavu-core (apt-get install fonts-dejavu-core)")
    liberation = sorted(liberation_dir.glob("*.ttf")) if liberation_dir.is_dir() else []
    return tuple(dejavu + liberation)


@functools.lru_cache(maxsize=1024)
def _font(path: Path, pixels: int) -> ImageFont.FreeTypeFont:
    """Loading a face costs about a millisecond; labels reuse a few hundred (font, size) pairs."""
    return ImageFont.truetype(str(path), pixels)


def _label_background(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper: one colour or a linear gradient between two.  Returns (image, mean colour)."""
    first = _random_colour(rng, value=(0.1, 1.0))
    if rng.random() < 0.6:
        return np.full((size, size, 3), _to_uint8(first), np.uint8), first
    # A gentle gradient, so that ink chosen against the mean colour reads all over the label.
    second = np.clip(first + rng.normal(0, 35, 3).astype(np.float32), 0, 255)
    along = _rotated_axis(size, float(rng.uniform(0, 2 * np.pi)))
    ramp = _normalise(along)[..., None]
    return _to_uint8(first + ramp * (second - first)), (first + second) / 2


def _ink_colours(rng: np.random.Generator, paper: np.ndarray, count: int) -> list[tuple[int, int, int]]:
    """Ink that reads on the paper: well darker than light paper, well lighter than dark paper."""
    inks = [_colour_against(rng, _luminance(paper), MIN_INK_CONTRAST) for _ in range(count)]
    return [tuple(int(c) for c in _to_uint8(ink)) for ink in inks]


def _random_word(rng: np.random.Generator) -> str:
    letters = rng.integers(0, len(LABEL_ALPHABET), int(rng.integers(2, 11)))
    word = "".join(LABEL_ALPHABET[i] for i in letters)
    return [word, word.upper(), word.lower(), word.capitalize()][int(rng.integers(4))]


def _fitting_line(rng: np.random.Generator, font: ImageFont.FreeTypeFont, max_width: float) -> str:
    """1-5 random words, fewer if they would run past the label's margin."""
    words = [_random_word(rng) for _ in range(int(rng.integers(1, 6)))]
    while len(words) > 1 and font.getlength(" ".join(words)) > max_width:
        words.pop()
    return " ".join(words)


def _draw_logos(draw: ImageDraw.ImageDraw, rng: np.random.Generator, size: int,
                inks: list[tuple[int, int, int]]) -> None:
    """1-3 logo-like marks: discs, rings, regular polygons."""
    for _ in range(int(rng.integers(1, 4))):
        colour = inks[int(rng.integers(len(inks)))]
        cx, cy = (float(c) for c in rng.uniform(0.1, 0.9, 2) * size)
        radius = float(rng.uniform(0.04, 0.15) * size)
        box = (cx - radius, cy - radius, cx + radius, cy + radius)
        kind = int(rng.integers(3))
        if kind == 0:
            draw.ellipse(box, fill=colour)
        elif kind == 1:
            draw.ellipse(box, outline=colour, width=max(1, int(radius * rng.uniform(0.15, 0.4))))
        else:
            draw.regular_polygon((cx, cy, radius), int(rng.integers(3, 9)), rotation=float(rng.uniform(0, 360)),
                                 fill=colour)


def _draw_text_lines(draw: ImageDraw.ImageDraw, rng: np.random.Generator, size: int,
                     fonts: list[Path], inks: list[tuple[int, int, int]], margin: int) -> None:
    """Lines of random words down the label: a large first line (the product name), then smaller
    ones, left-aligned or centred, with the odd rule between blocks."""
    centred = rng.random() < 0.4
    y = float(margin)
    first = True
    while True:
        fraction = rng.uniform(0.08, 0.16) if first else rng.uniform(0.025, 0.09)
        pixels = max(6, int(fraction * size))
        if y + pixels > size - margin:
            break
        font = _font(fonts[int(rng.integers(len(fonts)))], pixels)
        text = _fitting_line(rng, font, size - 2 * margin)
        x = (size - font.getlength(text)) / 2 if centred else margin
        draw.text((x, y), text, font=font, fill=inks[int(rng.integers(len(inks)))])
        y += pixels * rng.uniform(1.15, 1.6)
        if rng.random() < 0.15:
            draw.line((margin, y, size - margin, y), fill=inks[0], width=max(1, size // 200))
            y += pixels * 0.4
        first = False


def _draw_border(draw: ImageDraw.ImageDraw, rng: np.random.Generator, size: int,
                 ink: tuple[int, int, int]) -> None:
    """A frame, sometimes doubled by a thin inner line."""
    inset = int(rng.uniform(0.0, 0.03) * size)
    width = max(1, int(rng.uniform(0.004, 0.02) * size))
    draw.rectangle((inset, inset, size - 1 - inset, size - 1 - inset), outline=ink, width=width)
    if rng.random() < 0.4:
        inner = inset + width + max(2, size // 100)
        draw.rectangle((inner, inner, size - 1 - inner, size - 1 - inner), outline=ink, width=max(1, width // 3))


def _label_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    all_fonts = _font_files(DEJAVU_FONT_DIR, LIBERATION_FONT_DIR)
    fonts = [all_fonts[i] for i in rng.choice(len(all_fonts), int(rng.integers(1, 4)), replace=False)]
    paper, paper_colour = _label_background(rng, size)
    inks = _ink_colours(rng, paper_colour, 3)
    label = Image.fromarray(paper)
    draw = ImageDraw.Draw(label)
    _draw_logos(draw, rng, size, inks + [tuple(int(c) for c in _to_uint8(_random_colour(rng)))])
    margin = int(rng.uniform(0.05, 0.1) * size)
    _draw_text_lines(draw, rng, size, fonts, inks, margin)
    _draw_border(draw, rng, size, inks[int(rng.integers(len(inks)))])
    return np.asarray(label).copy()


# ----------------------------------------------------------------------------- photographs


def _skimage_photo(name: str) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        import skimage.data  # noqa: PLC0415 - a training-side dependency: imported only when a photo is needed

        image = getattr(skimage.data, name)()
        return image[0] if isinstance(image, tuple) else image  # stereo_motorcycle: (left, right, disparity)

    return load


def _matplotlib_photo(file_name: str) -> Callable[[], np.ndarray]:
    def load() -> np.ndarray:
        from matplotlib import cbook  # noqa: PLC0415 - as skimage: only when its photo is needed

        with Image.open(cbook.get_sample_data(file_name, asfileobj=False)) as image:
            return np.asarray(image.convert("RGB"))

    return load


# Real photographs bundled in the scikit-image wheel (only the files shipped in the wheel; the
# others need a download) and in matplotlib.  Left out: synthetic images (colour wheel, logos,
# masks), the fundus photo (mostly a black mask), the motion-blurred clock (almost no detail) and
# the stereo pair's right view (the left one is in).
PHOTO_LOADERS: dict[str, Callable[[], np.ndarray]] = {
    "astronaut": _skimage_photo("astronaut"),
    "brick": _skimage_photo("brick"),
    "camera": _skimage_photo("camera"),
    "chelsea": _skimage_photo("chelsea"),
    "coffee": _skimage_photo("coffee"),
    "coins": _skimage_photo("coins"),
    "grace_hopper": _matplotlib_photo("grace_hopper.jpg"),
    "grass": _skimage_photo("grass"),
    "gravel": _skimage_photo("gravel"),
    "hubble_deep_field": _skimage_photo("hubble_deep_field"),
    "immunohistochemistry": _skimage_photo("immunohistochemistry"),
    "moon": _skimage_photo("moon"),
    "motorcycle": _skimage_photo("stereo_motorcycle"),
    "page": _skimage_photo("page"),
    "rocket": _skimage_photo("rocket"),
    "text": _skimage_photo("text"),
}
_SORTED_PHOTOS = tuple(sorted(PHOTO_LOADERS))
HELD_OUT_PHOTOS: tuple[str, ...] = _SORTED_PHOTOS[2::3]  # every third by name
TRAIN_PHOTOS: tuple[str, ...] = tuple(name for name in _SORTED_PHOTOS if name not in HELD_OUT_PHOTOS)


@functools.cache
def _load_photo(name: str) -> np.ndarray:
    """A photo as a read-only (H, W, 3) uint8 RGB array; grey photos are replicated to three
    channels (the colour jitter tints them)."""
    image = np.asarray(PHOTO_LOADERS[name]())
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    image = np.ascontiguousarray(image[..., :3], dtype=np.uint8)
    image.setflags(write=False)  # shared by every later crop
    return image


def _pick_photo(rng: np.random.Generator, held_out: bool) -> np.ndarray:
    names = photo_names(held_out)
    return _load_photo(names[int(rng.integers(len(names)))])


def _random_crop(rng: np.random.Generator, photo: np.ndarray, aspect: float, min_scale: float) -> np.ndarray:
    """A window of aspect ``aspect`` (width / height), ``min_scale``-1 times the largest that fits."""
    height, width = photo.shape[:2]
    full_width = min(width, height * aspect)
    crop_width = full_width * rng.uniform(min_scale, 1.0)
    crop_height = crop_width / aspect
    w, h = max(1, round(crop_width)), max(1, round(crop_height))
    left, top = int(rng.integers(0, width - w + 1)), int(rng.integers(0, height - h + 1))
    return photo[top:top + h, left:left + w]


def _resize(image: np.ndarray, width: int, height: int) -> np.ndarray:
    shrinking = width < image.shape[1]
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def _random_flip(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Mirrors left-right half of the time, upside down a fifth of the time."""
    if rng.random() < 0.5:
        image = image[:, ::-1]
    if rng.random() < 0.2:
        image = image[::-1]
    return image


def _hue_rotation(angle: float) -> np.ndarray:
    """The 3x3 RGB matrix rotating colours by ``angle`` about the grey axis (a hue shift)."""
    cos, sin = np.cos(angle), np.sin(angle)
    third, root = 1.0 / 3.0, np.sqrt(1.0 / 3.0)
    a = cos + (1 - cos) * third
    b = third * (1 - cos) - root * sin
    c = third * (1 - cos) + root * sin
    return np.array([[a, b, c], [c, a, b], [b, c, a]])


def _jitter_colours(rng: np.random.Generator, image: np.ndarray) -> np.ndarray:
    """Hue shift, saturation, contrast, brightness and white balance folded into one affine colour
    transform (one pass of cv2.transform, saturating to uint8)."""
    saturation = rng.uniform(0.4, 1.3)
    luma = np.array([0.299, 0.587, 0.114])
    saturate = saturation * np.eye(3) + (1 - saturation) * np.outer(np.ones(3), luma)
    gains = rng.uniform(0.6, 1.3) * rng.uniform(0.8, 1.2, 3)  # brightness x white balance
    colour = np.diag(gains) @ saturate @ _hue_rotation(rng.uniform(-0.45, 0.45))
    contrast = rng.uniform(0.7, 1.3)
    image = np.ascontiguousarray(image)  # flips are views with negative strides
    mean = np.array(cv2.mean(image)[:3])
    offset = (1 - contrast) * (colour @ mean)  # contrast about the image's mean colour
    return cv2.transform(image, np.hstack([contrast * colour, offset[:, None]]))


def _photo_texture(rng: np.random.Generator, size: int, held_out: bool) -> np.ndarray:
    """A square crop of half the photo's short side or more (so most keep their fine detail)."""
    crop = _random_crop(rng, _pick_photo(rng, held_out), 1.0, min_scale=0.5)
    return _jitter_colours(rng, _random_flip(rng, _resize(crop, size, size)))


_FAMILY_GENERATORS: dict[str, Callable[[np.random.Generator, int], np.ndarray]] = {
    "noise": _noise_texture,
    "wood": _wood_texture,
    "marble": _marble_texture,
    "fabric": _fabric_texture,
    "stripes": _stripes_texture,
    "checks": _checks_texture,
    "label": _label_texture,
    WEAK_FAMILY: _gradient_texture,
    FLAT_FAMILY: _flat_texture,
}
