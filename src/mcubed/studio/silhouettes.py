"""Silhouettes by background subtraction, robust to soft shadows and sensor noise.

Each pixel's colour I is compared with the background's E in the manner of
Horprasert, Harwood and Davis (1999): the *brightness distortion* α is the
scale that brings E closest to I, the *chromaticity distortion* CD the distance
left, ``|I − α E|``, both with each channel measured in units of the camera's
noise σ. Noise moves a background pixel a little in both; a shadow darkens it
(α < 1) but keeps its chromaticity (small CD); the subject changes the colour
(large CD) or the brightness beyond what a shadow does. So a pixel is

* foreground if CD is beyond the noise, or if its brightness changed beyond
  what lighting does: darker than ``shadow_min_brightness`` times the
  background, or brighter than ``highlight_max_brightness`` times it (by
  default 1.25: fixed studio lights hardly brighten the background when a
  subject walks in);
* background otherwise (noise, a shadow, or, if allowed, a highlight as
  Horprasert et al. call a brightening of unchanged chromaticity).

So a subject of the background's own hue is found only where it is much darker
or brighter than the background: a limit of every colour-based subtraction.

Every threshold comes from the camera's own statistics: σ per channel is the
robust spread (median absolute deviation) of ``I − E`` over sample frames,
where most pixels are background, and the spread of CD and of the brightness
change over those pixels scales the tests; ``noise_factor`` says how many
spreads count as "beyond the noise". Without a background image the
background is learnt: the per-pixel temporal median of a bounded sample of
frames (the subject must move, or the median keeps it).

The raw mask is cleaned morphologically (closing then opening with a disc
whose radius is a fraction of the image diagonal), components smaller than a
fraction of the image are dropped and holes smaller than that are filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "STATS_FRAMES",
    "BackgroundModel",
    "SilhouetteOptions",
    "clean_mask",
    "learn_background",
    "sample_indices",
    "silhouette",
    "subtract_background",
]

#: Median of the chi distribution with 2 degrees of freedom (CD of pure noise).
_CHI2_MEDIAN = float(np.sqrt(2.0 * np.log(2.0)))
#: Median absolute deviation to standard deviation, for normal noise.
_MAD_TO_SIGMA = 1.4826
#: Smallest noise accepted, in grey levels: the quantisation of 8-bit images.
_MIN_SIGMA = 0.5
#: Frames (of the sample) the noise statistics are taken over.
STATS_FRAMES = 4


@dataclass(frozen=True)
class SilhouetteOptions:
    """How silhouettes are taken from images.

    Attributes
    ----------
    noise_factor : float
        A pixel differs from the background when its chromaticity or
        brightness change exceeds this many times the camera's noise spread.
    shadow_min_brightness : float
        The darkest a shadow makes the background, as a fraction of its
        brightness; darker pixels of unchanged chromaticity are foreground.
    highlight_max_brightness : float
        The brightest lighting makes the background, the same way. Under a
        studio's fixed lights the subject shades the background but hardly
        lights it, and a bright subject before a dark wall of a similar hue
        would pass for a highlight; the 25 % allowed cover a learnt
        background, whose median may hold some of the subject's shadow.
    sample_frames : int
        Frames sampled (evenly over the sequence) to learn a background and
        the noise statistics.
    smoothing_fraction : float
        Radius of the opening and closing disc, as a fraction of the image diagonal.
    min_area_fraction : float
        Components and holes smaller than this fraction of the image are
        dropped and filled.
    """

    noise_factor: float = 4.0
    shadow_min_brightness: float = 0.4
    highlight_max_brightness: float = 1.25
    sample_frames: int = 25
    smoothing_fraction: float = 0.0025
    min_area_fraction: float = 2e-4

    def validate(self) -> None:
        from ..errors import ParameterError

        if not self.noise_factor > 0:
            raise ParameterError(f"noise_factor must be positive, not {self.noise_factor}")
        if not 0.0 < self.shadow_min_brightness < 1.0:
            raise ParameterError("shadow_min_brightness must be between 0 and 1, "
                                 f"not {self.shadow_min_brightness}")
        if not self.highlight_max_brightness >= 1.0:
            raise ParameterError("highlight_max_brightness must be at least 1, "
                                 f"not {self.highlight_max_brightness}")
        if self.sample_frames < 1:
            raise ParameterError(f"sample_frames must be at least 1, not {self.sample_frames}")
        if not (0.0 <= self.smoothing_fraction < 0.1 and 0.0 <= self.min_area_fraction < 0.5):
            raise ParameterError("smoothing_fraction and min_area_fraction must be small fractions")


@dataclass(frozen=True)
class BackgroundModel:
    """A camera's background and noise statistics.

    Attributes
    ----------
    colour : ndarray [H, W, 3] float32
        Expected background colour E.
    sigma : ndarray [3]
        Noise standard deviation per channel, grey levels.
    cd_scale : float
        Spread of the chromaticity distortion of background pixels, in σ units
        (1 for independent normal noise).
    brightness_scale : float
        Spread of the brightness change of background pixels, in σ units.
    learnt : bool
        Whether the colour is a temporal median of frames rather than an image.
    """

    colour: np.ndarray
    sigma: np.ndarray
    cd_scale: float
    brightness_scale: float
    learnt: bool = False

    def __post_init__(self):
        # What every image is compared with, per camera: the background in noise
        # units, channel planes first, and its squared norm.
        w = (1.0 / np.asarray(self.sigma, dtype=np.float64)).astype(np.float32)
        en = np.ascontiguousarray(np.moveaxis(np.asarray(self.colour, np.float32) * w, 2, 0))
        e2 = en[0] * en[0] + en[1] * en[1] + en[2] * en[2]
        # Black background pixels have no brightness to scale: α = 0 there, so CD = |I|.
        inv_e2 = np.where(e2 > 1e-6, 1.0 / np.maximum(e2, 1e-6), 0.0).astype(np.float32)
        object.__setattr__(self, "_w", w)
        object.__setattr__(self, "_en", en)
        object.__setattr__(self, "_inv_e2", inv_e2)
        object.__setattr__(self, "_norm", np.sqrt(e2))

    @classmethod
    def fit(cls, frames: list[np.ndarray], background: np.ndarray | None = None) -> "BackgroundModel":
        """The model of one camera from sample frames (uint8 [H, W, 3]) and its
        empty-studio image if there is one (else the frames' temporal median)."""
        learnt = background is None
        colour = learn_background(frames) if learnt else np.asarray(background, dtype=np.float32)
        # Noise statistics from a few of the frames: bounded memory, and enough pixels.
        stats_frames = [frames[i] for i in sample_indices(len(frames), STATS_FRAMES)]
        diffs = np.stack([np.asarray(f, np.float32) - colour for f in stats_frames]).reshape(-1, 3)
        med = np.median(diffs, axis=0)
        sigma = np.maximum(_MAD_TO_SIGMA * np.median(np.abs(diffs - med), axis=0), _MIN_SIGMA)
        model = cls(colour, sigma.astype(np.float64), 1.0, 1.0, learnt)
        cds, betas = [], []
        for f in stats_frames:
            cd, beta, _ = model.distortions(f)
            cds.append(cd.ravel())
            betas.append(beta.ravel())
        cd, beta = np.concatenate(cds), np.concatenate(betas)
        cd_scale = max(float(np.median(cd)) / _CHI2_MEDIAN, 1.0)
        b_med = float(np.median(beta))
        b_scale = max(_MAD_TO_SIGMA * float(np.median(np.abs(beta - b_med))), 1.0)
        return cls(colour, sigma.astype(np.float64), cd_scale, b_scale, learnt)

    def distortions(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Chromaticity distortion CD and brightness change β = (α − 1)|E| (both
        in σ units) and brightness distortion α of every pixel of ``image``."""
        img = np.asarray(image)
        w, en = self._w, self._en  # type: ignore[attr-defined]
        i0 = img[:, :, 0] * w[0]
        i1 = img[:, :, 1] * w[1]
        i2 = img[:, :, 2] * w[2]
        dot = i0 * en[0] + i1 * en[1] + i2 * en[2]
        alpha = dot * self._inv_e2  # type: ignore[attr-defined]
        # |I − αE|² = |I|² − α (I·E) at the best α.
        cd2 = i0 * i0 + i1 * i1 + i2 * i2 - alpha * dot
        cd = np.sqrt(np.maximum(cd2, 0.0, out=cd2), out=cd2)
        beta = (alpha - 1.0) * self._norm  # type: ignore[attr-defined]
        return cd, beta, alpha


def learn_background(frames: list[np.ndarray]) -> np.ndarray:
    """The per-pixel temporal median of frames (uint8 [H, W, 3]) as float32,
    a band of rows at a time (bounded memory)."""
    h = frames[0].shape[0]
    out = np.empty(frames[0].shape, dtype=np.float32)
    step = max(1, 2**20 // max(1, frames[0][0].size * len(frames)))
    for r in range(0, h, step):
        out[r:r + step] = np.median(np.stack([f[r:r + step] for f in frames]), axis=0)
    return out


def sample_indices(n_frames: int, count: int) -> np.ndarray:
    """Up to ``count`` frame indices spread evenly over a sequence."""
    return np.unique(np.linspace(0, n_frames - 1, min(count, n_frames)).round().astype(int))


def subtract_background(image: np.ndarray, model: BackgroundModel,
                        options: SilhouetteOptions = SilhouetteOptions()) -> tuple[np.ndarray, np.ndarray]:
    """Raw foreground and shadow masks (bool [H, W]) of one image, uncleaned."""
    cd, beta, alpha = model.distortions(image)
    k = options.noise_factor
    changed_colour = cd > k * model.cd_scale
    noise_only = np.abs(beta) <= k * model.brightness_scale
    # Same chromaticity, brightness changed within what lighting does: a shadow
    # (darker) or a highlight (brighter, up to the inverse factor).
    lit = (alpha >= options.shadow_min_brightness) & (alpha <= options.highlight_max_brightness)
    shadow = ~changed_colour & ~noise_only & lit & (alpha < 1.0)
    foreground = changed_colour | (~noise_only & ~lit)
    return foreground, shadow


def clean_mask(mask: np.ndarray, options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """Opening, closing, small components dropped and small holes filled."""
    import cv2

    h, w = mask.shape
    m = np.ascontiguousarray(mask, dtype=np.uint8)
    r = int(round(options.smoothing_fraction * np.hypot(h, w)))
    if r > 0:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        # Closing first: where the subject is close to the background's colour
        # its pixels pass the test only here and there, and an opening first
        # would remove them; a silhouette missing a limb loses it from the
        # visual hull, while a speck too many is carved away by the other views.
        # Padded so that the border does not erode the subject.
        m = cv2.morphologyEx(cv2.copyMakeBorder(m, r, r, r, r, cv2.BORDER_REPLICATE),
                             cv2.MORPH_CLOSE, disc)[r:-r, r:-r]
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, disc)
    min_area = options.min_area_fraction * h * w
    m = _drop_small(m, min_area)
    # Holes: background components not touching the border, filled when small.
    holes = _drop_small(np.pad(1 - m, 1, constant_values=1), min_area, keep_border=True)[1:-1, 1:-1]
    return (m | (1 - holes)).astype(bool)


def _drop_small(m: np.ndarray, min_area: float, keep_border: bool = False) -> np.ndarray:
    """``m`` (uint8 0/1) without its 8-connected components smaller than ``min_area``
    (with ``keep_border``, the component at pixel (0, 0) always stays)."""
    import cv2

    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False  # label 0 is the zero pixels
    if keep_border:
        keep[labels[0, 0]] = True
    return keep[labels].astype(np.uint8)


def silhouette(image: np.ndarray, model: BackgroundModel,
               options: SilhouetteOptions = SilhouetteOptions()) -> np.ndarray:
    """The cleaned silhouette (bool [H, W]) of one image against a background model."""
    foreground, _ = subtract_background(image, model, options)
    return clean_mask(foreground, options)
