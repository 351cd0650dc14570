"""GKNet's networks: backbones, necks, the deformable convolution, the non-local block and heads.

Plain torch, nothing compiled, nothing downloaded. Written from the paper, the DLA paper (Yu et al.
2018), CornerNet / CenterNet and the GKNet release's network files (read, not copied).

Shapes (B = batch, C = orientation classes, R = 4):

* input ``(B, 3, H, W)`` float, already normalised (RG-D, per-channel mean / std: ``gknet.data``);
  H and W multiples of 32 (the hourglasses: 128; AlexNet at least 64);
* output ``dict`` of raw maps at ``(H / 4, W / 4)``, exactly what :func:`gknet.decode.decode` and
  :func:`gknet.losses.gknet_loss` consume: ``lm``, ``rm`` ``(B, C, H/4, W/4)`` logits; ``lm_tag``,
  ``rm_tag`` ``(B, 1, ...)`` embeddings; ``lm_reg``, ``rm_reg`` ``(B, 2, ...)`` offsets (x, y) in
  heatmap pixels; ``ct`` ``(B, 1, ...)`` centre logits; ``ct_reg`` ``(B, 2, ...)`` the centre offset
  (the release's architectures by default). ``hg104`` in training mode returns a list of such
  dicts, one per stack (:mod:`gknet.models.hourglass`).

The validation heads (``ct``, ``ct_reg``) read the features, the grasp-hypotheses heads their
non-local transform (paper Fig. 2).

Modules
-------
==================  ==========================================================================
``registry``        :data:`ARCHS`, :class:`ArchSpec`, :func:`build_model`, parameter counts,
                    :func:`arch_table` (``gknet archs``), what 1.0 checkpoints' arch names mean
``dla``             DLA-34, DLA-up / IDA-up with plain or deformable nodes, ``DLASegGKNet``
                    (``dla34``)
``dcn``             DCNv2 (``DCN``, ``deform_conv2d``) in plain torch
``resnet``          ResNet-18 / 50 and the release's ResNet GKNet
``vgg``             VGG-16 (BN) and the release's VGG GKNet
``alexnet``         AlexNet (release or power-of-two paddings) and the release's AlexNet GKNet
``hourglass``       the release's stacked hourglass GKNet (``hg52``, ``hg104``)
``necks``           the plain deconvolution neck; the release's deconvolution layers and the
                    base class of its ResNet / VGG / AlexNet GKNets
``nonlocal_block``  the non-local block in gknet's and in the release's parameter names
``heads``           the heads declared once, built, biased and applied
``gknet``           ``GKNet``: the generic base + neck + heads network of the plain variants
``loading``         :func:`load_init_weights`, :data:`KEY_MAPS`, :class:`LoadReport`, the release's
                    key map per architecture
``release_import``  the release's trained checkpoints as gknet checkpoints (``gknet import-official``)
``layers``          small shared blocks: widths, BatchNorm, bilinear upsamplers, input checks
==================  ==========================================================================

Architectures: the release's seven (``dla34``, ``resnet18``, ``resnet50``, ``vgg16``, ``alexnet``,
``hg52``, ``hg104``: module for module the release's networks, with its state-dict keys) and the
plain ones (``dla34-plain``, ``resnet18-plain``, ``resnet50-plain``, ``vgg16-plain``,
``alexnet-plain``, ``dla34-tiny``, ``resnet18-tiny``): see :mod:`gknet.models.registry`.
"""

from gknet.models.gknet import GKNet
from gknet.models.heads import HEATMAP_BIAS, HEATMAP_HEADS, VALIDATION_HEADS, gknet_heads
from gknet.models.layers import INPUT_MULTIPLE, STRIDE
from gknet.models.loading import (
    KEY_MAPS,
    RELEASE_DROPPED_KEYS,
    RELEASE_KEY_MAPS,
    LoadReport,
    PartialInitError,
    load_init_weights,
    map_release_state_dict,
)
from gknet.models.nonlocal_block import NonLocalBlock, ReleaseNonLocalBlock
from gknet.models.registry import (
    ARCH_RENAMES_1_0,
    ARCHS,
    PAPER_BACKBONE_PARAMS,
    RELEASE_ARCHS,
    ArchSpec,
    arch_table,
    build_model,
    count_parameters,
    parameter_breakdown,
)

__all__ = [
    "ARCHS",
    "ARCH_RENAMES_1_0",
    "ArchSpec",
    "GKNet",
    "HEATMAP_BIAS",
    "HEATMAP_HEADS",
    "INPUT_MULTIPLE",
    "KEY_MAPS",
    "LoadReport",
    "NonLocalBlock",
    "PartialInitError",
    "PAPER_BACKBONE_PARAMS",
    "RELEASE_ARCHS",
    "RELEASE_DROPPED_KEYS",
    "RELEASE_KEY_MAPS",
    "ReleaseNonLocalBlock",
    "STRIDE",
    "VALIDATION_HEADS",
    "arch_table",
    "build_model",
    "count_parameters",
    "gknet_heads",
    "load_init_weights",
    "map_release_state_dict",
    "parameter_breakdown",
]
