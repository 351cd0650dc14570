"""The training feed: a torch Dataset over a gkdata store, augmentation through one affine, targets.

Per sample (``GraspDataset[i]``):

1. **Read** the RGB image, the depth map and the grasps of one store sample with
   :meth:`gkdata.store.Store.read`: only those three arrays are decoded (not the stereo depth or
   the mask, which a full ``store[key]`` also inflates).
2. **RG-D** (paper, "Cornell Dataset": the depth channel replaces blue, scaled to the range of the
   colour data, [0, 255]). Depth is scaled per image by robust min-max over its valid pixels:
   ``lo`` / ``hi`` = the ``clip`` and ``1 - clip`` quantiles (0.5 % / 99.5 % by default) of the
   finite depths, taken on a regular grid of about 65k pixels; ``blue = round(255 (d - lo) /
   (hi - lo))`` clipped to [0, 255], so near is dark and far is bright. Invalid depth (NaN, inf)
   becomes ``fill`` (255: as far as the farthest valid depth, i.e. background-like). The scaling
   is computed on the source image, before any augmentation, so a random crop never changes the
   depth values. ``DepthOptions(fixed_range=(near, far))`` uses a fixed range in metres instead.
   Why per image: the paper gives no range and GKNet's published statistics (depth mean 0.20 /
   std 0.09 on AJD) cannot be traced to one; a fixed range needs per-dataset knowledge (Jacquard
   depth spans ~1.40-1.57 m, the GG-CNN Cornell TIFFs ~0.76-2.03 m), a per-image range adapts to
   both and uses all 256 levels. The price: absolute depth is lost (only relative depth is seen).
3. **One affine**: ``matrix = A @ L`` where ``L`` is :func:`gkdata.geometry.letterbox_matrix`
   (source -> ``input_size``, exactly as :mod:`gknet.evaluate` maps grasps) and ``A`` the random
   augmentation in input pixels (an optional left-right flip, scale and rotation about the input
   centre, then a shift); the identity without augmentation. The RG-D image goes through
   ``cv2.warpAffine`` (bilinear; padding RGB 0 and depth ``fill``) and the grasps through
   :func:`gkdata.geometry.affine_grasps` with that same matrix. Downscaling is anti-aliased: an
   integer box reduction (``INTER_AREA``) and/or a Gaussian prefilter of sigma ``(1/s - 1)/2``
   (the rule :mod:`gkdata.curate` uses to build the AJD), folded into the matrix so the mapping
   of source to input pixels stays exactly ``matrix``.
4. **Targets** from the mapped grasps: :func:`gkdata.render.render_targets` then
   :func:`gkdata.render.pad_targets` (first ``max_grasps`` kept grasps, a validity ``mask``).
5. **Whitening**: ``input = (v / 255 - mean) / std`` per channel (a 256-entry lookup table).
   With colour augmentation (:mod:`gknet.data.color`, training only) the release's brightness,
   contrast, saturation and PCA lighting act on ``v / 255`` first, depth included unless
   ``ColorOptions(depth=False)``.

Batches: a DataLoader fetches a batch through :meth:`GraspDataset.__getitems__`, which allocates
the batch tensors of the large fields (``input``, ``lm``, ``rm``, ``ct``; in shared memory inside
a worker) and has each example written straight into its slot; :func:`collate` recognises them
and returns those tensors instead of stacking copies. The result is the same as collating
``[dataset[i] for i in items]``. The intermediate images of a sample (RG-D, prefilters, warp) are
per-thread work arrays reused from sample to sample.

Randomness: the augmentation of sample ``i`` in epoch ``e`` uses
``numpy.random.default_rng([seed, e, i])``; nothing uses a global RNG, so a sample is the same
whatever the number of workers or the order in which they fetch. The epoch travels with each
index from :class:`EpochSampler` (items are ``(epoch, index)`` pairs), so persistent workers
see epoch changes too; plain integer indexing uses :meth:`GraspDataset.set_epoch`'s epoch.

Bad samples (unreadable arrays, no depth, sizes that disagree) do not stop an epoch: the sample
is replaced by the next index (``i + 1``, ``i + 2``... with RNG ``[seed, e, i, attempt]``), a
:class:`BadSampleWarning` (:mod:`gknet.bad_samples`) names the key and the error the first time
that key fails in a process, and ``dataset.bad_samples`` (per process) counts them;
:func:`gknet.bad_samples.collect_bad_samples` gathers the warnings into one summary line (what the
``gknet`` commands print). After ``max_skips`` consecutive failures a :class:`SampleError` is raised: a broken
store fails loudly instead of silently training on nothing.

The package, in the order a sample flows through it (each module imports only those above it)::

    rgd.py            gkdata.rgd's RG-D rule into per-thread work arrays (DepthOptions is gkdata.rgd's)
    normalization.py  Normalization (mean / std whitening), the paper's statistics
    augment.py        AugmentOptions, sample_rng, augment_matrix (the random affine)
    color.py          ColorOptions, color_augment (the release's colour augmentation)
    warp.py           compose_affine, the anti-aliased warp of an image by a matrix
    transform.py      GraspTransform (arrays -> one example), transform_options (from a checkpoint)
    batch.py          collate, the batch tensors examples are written into
    dataset.py        GraspDataset (a store's samples), split_keys, compute_normalization
    loading.py        EpochSampler, worker_init, make_loader, set_epoch

Everything callers use is exported here (``from gknet.data import GraspDataset``).
"""

from gknet.bad_samples import BadSampleWarning

from .augment import AugmentOptions, augment_matrix, sample_rng
from .batch import collate
from .color import ColorOptions, color_augment
from .dataset import GraspDataset, SampleError, compute_normalization, split_keys
from .loading import EpochSampler, make_loader, set_epoch, worker_init
from .normalization import PAPER_NORMALIZATION, Normalization
from .transform import GraspTransform, transform_options
from .warp import compose_affine

__all__ = [
    "AugmentOptions",
    "ColorOptions",
    "color_augment",
    "Normalization",
    "PAPER_NORMALIZATION",
    "SampleError",
    "BadSampleWarning",
    "GraspTransform",
    "GraspDataset",
    "EpochSampler",
    "transform_options",
    "augment_matrix",
    "compose_affine",
    "sample_rng",
    "split_keys",
    "compute_normalization",
    "collate",
    "make_loader",
    "set_epoch",
    "worker_init",
]
