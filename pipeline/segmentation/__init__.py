"""Silhouettes of the catheter in each camera (thesis §2.4: the stereo system's masks for carving).

Background difference, with what each image says about itself and what we know before looking
(issue 13, item 2):

* **Gain and offset** per frame (flicker, auto-exposure): ``image ~ a * background + b``,
  fitted robustly on sample bands of the image (:mod:`.stats`); the difference is taken against
  the fitted background. A shadow only darkens the backdrop by a ratio (its texture stays), so
  it is what ``a`` does locally; it is told from the catheter below.
* **Thresholds from the measured noise**: the noise sigma (DN) is the MAD of the residual over
  the sample bands, per pixel and per f x f block mean (``coarse_factor``). Detection runs on the
  block means (noise f times lower for white noise: a tube ~28 px wide is ~7 blocks): seeds
  above ``k_strong`` sigma, grown by hysteresis over the 8-connected blocks above ``k_weak``
  sigma (never below ``min_strong_dn`` / ``min_weak_dn``: a noise-free image has sigma ~0).
* **Full resolution only in the box** of the coarse foreground (plus what the later steps
  reach), and only near it: the difference, smoothed by a Gaussian just wide enough for the
  measured contrast-to-noise (``edge_snr``: none on a clean image, ~1 px at CNR 2, at most a
  sixth of the tube's width), above ``k_weak`` times its noise; the edge at half the local
  contrast (a blurred step crosses 50 % at the true edge): half of the largest difference within
  ``half_max_px``, and, with a tube prior, of the block means within ``shadow_radius_tubes``
  tube widths. A shadow beside the body darkens the backdrop by ~25 %, far less than half the
  catheter's contrast, so it falls below half of the body's peak next to it (where the
  silhouette is wider than the tube), and there the body's edge is placed half way between the
  body's and the shadow's levels; a shadow cut off from the body is a component fainter than
  the body by more than ``min_contrast_of_main``. A light body's notch (a stretch in front of a
  backdrop as bright as itself) is filled where the tube's closing and a smoothed difference
  say it is body (``tube_close_fraction``).
* **A translucent tube** (a body whose contrast is under ``translucent_cnr`` times the noise,
  with a tube prior; :mod:`.translucent`): its contrast is its chord, fading to 0 at the rim,
  so half of it lies 13 % of the radius inside (2-3 px on the body, 6-8 px on the magnet at
  CNR 2: a thin silhouette, a short tip). There the difference is signed (its polarity from
  the coarse foreground) and smoothed by ``translucent_edge_sigma_px``, and the edge is where
  the blurred chord of the local radius (the silhouette's inscribed radius near the pixel)
  crosses its modelled share of the local peak (of a tube width, on a difference smoothed by
  a quarter tube width); a flat measured profile (an opaque body at low contrast) is cut at
  half instead. Other images never take this path (their masks are those of before, bit for
  bit).
* Morphological opening (sensor specks) and closing (gaps along the body); components: the
  body is the largest component that reaches the base (with a prior, :func:`tube_prior`: the
  base pose projected into each camera, the tube's width at that depth), else the largest;
  others are kept if at least ``min_fraction_of_largest`` of it and as contrasted as
  ``min_contrast_of_main`` of it (a magnet separated from the body by a specular highlight),
  never more than ``max_components``; small holes (highlights) filled.
* **A region of interest** (``roi=`` per camera, e.g. :func:`roi_around` the previous frame's
  silhouette): the coarse pass and everything after it run in the box alone; only the sample
  bands (gain, offset, noise; ~0.3 ms) span the image, so the thresholds, and hence the masks
  of a catheter inside the ROI, are those of the full frame.
* **Speed** (issues 13/15): the full-resolution steps run in a *work box*, the blocks near the
  coarse foreground grown by what the steps read (the half-maximum window, the smoothing, the
  tube closing), and the morphology, components, holes and closing on the foreground's own box
  and a ring of background; the frame statistics, block means, hysteresis (a flood fill from
  the seeds), box difference, threshold and half-maximum/shadow cuts are compiled
  (:mod:`.kernels`), each with the same float32 arithmetic as the NumPy/OpenCV steps it
  replaced (tests/segmentation/test_fast_paths.py holds those as references): the masks are
  those of the straightforward chain, bit for bit; the noise sigma differs by ~1e-6 (a float64
  sum of squares instead of a float32 BLAS dot). Also compiled, bit for bit
  (tests/segmentation/test_kernels_bits_coarse_edge.py): the coarse pass in one pass with the growth from
  the seeds it lists (:mod:`.kernels_coarse`), the frame statistics' residuals, the opening,
  closing and tube closing on bit-packed rows (:mod:`.kernels_bits`; the tube closing's two
  distance transforms are a closing by the 3 x 3 chamfer ball), the half-maximum cut over each
  row's span of set pixels (:mod:`.kernels_edge`), and the shadow's zone on its own box.

Quality figures per camera in ``Silhouettes.quality`` (:func:`segment` lists the keys): the
figure in [0, 1] (share of the foreground kept times the contrast margin), the measured noise,
the silhouette's contrast-to-noise ratio, whether it touches the image border, the fraction of
the expected tube length found (area / width over the catheter's length at the base's scale),
whether it reaches the base.

The background comes from ``images/background_<cam>.png`` or, when a recording has none, is
learnt from its first frames, repaired and tested (:mod:`.background`), or refused with an error
that says what the recording needs. Bad frames are errors naming the camera: a silhouette over
more than ``max_foreground_fraction`` of the image (lights off, lens cap, a background that does
not match).
"""

from pipeline.segmentation.background import BackgroundModel, repair_background
from pipeline.segmentation.core import roi_around, segment, segment_one
from pipeline.segmentation.kernels import _count_box, _count_box_above, _label_areas
from pipeline.segmentation.prior import TubePrior, tube_prior
from pipeline.segmentation.stats import frame_stats, hysteresis

__all__ = [
    "BackgroundModel",
    "TubePrior",
    "_count_box",
    "_count_box_above",
    "_label_areas",
    "frame_stats",
    "hysteresis",
    "repair_background",
    "roi_around",
    "segment",
    "segment_one",
    "tube_prior",
]
