"""OETR: overlap estimation between two images with a transformer (Chen et al., AAAI 2022).

Given an image pair, one box per image around the region both images see. The network:

    backbone (each image alone) -> projection (1x1, or stride 2) -> MSF (stride x 2)
    -> sine positional encoding, added in every layer -> N x (self, cross) linear attention
    -> one learned query per image, decoded against its image's features
    -> WS-centerness (expected centre) + box head (sides t, l, b, r)  ->  box.

Backbones: the paper's ResNet-50 to layer3 (stride 16, so the transformer works at stride 32), or a
frozen pretrained stride-8 trunk (:mod:`oetr.model.trunks`: XFeat, EfficientNet-Lite0; transformer at
stride 16, or 32 with ``downsample`` as in ``lite``). With ``evidence`` the stride-8 features also carry
the verified correspondences of :mod:`oetr.model.evidence` (the ``lite`` preset). Configs and presets
are in :mod:`oetr.model.config`, checkpoint files and the checks on their contents in :mod:`oetr.model.checkpoint`.

Example:

    model = OETR.pretrained()  # the shipped lite model; or OETR.from_checkpoint("oetr.ckpt")
    boxes = model.predict(image0, image1, color="rgb")  # numpy uint8 images
    boxes["box0"], boxes["box1"]                          # xyxy in each image's own pixels

Just over 300 lines: the network's stages in the order its forward pass runs them, with ``predict`` and
the loaders, which read best together.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import Future
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from torch import nn

from oetr.model import inference
from oetr.model.inference import IMAGENET_MEAN, IMAGENET_STD

from .attention import CorrelationEncoder, sine_positional_encoding
from .backbone import ResNetTrunk, load_imagenet_weights
from .checkpoint import (
    SHIPPED_WEIGHTS,
    CheckpointError,
    check_weights,
    checkpoint_config,
    load_weights,
    read_checkpoint,
    write_checkpoint,
)
from .config import RESNET, OETRConfig, named_config
from .evidence import CELL, EVIDENCE_CHANNELS, MatchEvidence, evidence_thread
from .heads import BoxHead, CenterHead, QueryDecoder, clip_to_image, sides_to_xyxy
from .inputs import check_image, rgb_uint8
from .msf import MultiScaleFeatures
from .padding import extent_mask, strided_extent
from .trunks import TRUNKS


class OETR(nn.Module):
    """The overlap estimator. ``OETR("paper")``, ``OETR("small")``, ``OETR("lite")`` or
    ``OETR(OETRConfig(...))``; ``OETR.pretrained()`` is the trained ``lite`` network shipped with the package.

    Pixel convention: ``(0, 0)`` is the top-left corner of the top-left pixel; boxes are
    ``[x0, y0, x1, y1]``.
    """

    input_mean, input_std = IMAGENET_MEAN, IMAGENET_STD  # what forward's images are normalised with

    def __new__(cls, conf: OETRConfig | str | dict = "paper"):
        """The network of ``conf``'s architecture (:data:`NETWORKS`; ``official``:
        :class:`~oetr.model.official.OfficialOETR`)."""
        return super().__new__(NETWORKS.get(named_config(conf).architecture, cls) if cls is OETR else cls)

    def __init__(self, conf: OETRConfig | str | dict = "paper"):
        super().__init__()
        self.conf = conf = named_config(conf)
        if conf.backbone == RESNET:
            self.backbone = ResNetTrunk(conf.backbone_width, conf.backbone_blocks, conf.frozen_bn)
            backbone_stride = 16
        else:
            self.backbone = TRUNKS[conf.backbone]()
            backbone_stride = self.backbone.stride
        # Input pixels per cell of the correlated feature maps (MSF halves the resolution, so may the projection).
        self.stride = backbone_stride * (4 if conf.downsample else 2)
        self.evidence = MatchEvidence(concurrent=True) if conf.evidence else None
        channels = self.backbone.out_channels + (EVIDENCE_CHANNELS if conf.evidence else 0)
        if conf.downsample:
            self.input_proj = nn.Sequential(nn.Conv2d(channels, conf.dim, 3, stride=2, padding=1), nn.ReLU())
        else:
            self.input_proj = nn.Conv2d(channels, conf.dim, 1)
        self.msf = MultiScaleFeatures(conf.dim, conf.dim, conf.msf_kernels, conf.msf_channels)
        self.encoder = CorrelationEncoder(conf.dim, conf.heads, conf.encoder_layers, conf.mlp_ratio)
        self.query0 = nn.Parameter(torch.randn(1, 1, conf.dim))
        self.query1 = nn.Parameter(torch.randn(1, 1, conf.dim))
        self.decoder = QueryDecoder(conf.dim, conf.heads, conf.decoder_layers, conf.mlp_ratio)
        self.center_head = CenterHead(conf.dim, conf.head_groups, self.stride)
        self.box_head = BoxHead(conf.dim)

    def load_backbone_weights(self, path: str | Path | None = None) -> Path:
        """Load the backbone's pretrained weights from ``path``, or by default from where they are
        found offline: torchvision ResNet-50 ImageNet weights from torch hub's cache
        (:func:`oetr.model.backbone.load_imagenet_weights`), XFeat and EfficientNet-Lite0 weights from
        their wheels (:mod:`oetr.utils.wheels`). Returns the file used."""
        if self.conf.backbone == RESNET:
            return load_imagenet_weights(self.backbone, path)
        return self.backbone.load_pretrained(path)

    def forward(
        self, image0, image1, mask0=None, mask1=None, evidence0=None, evidence1=None, swapped: bool = True
    ) -> dict[str, torch.Tensor]:
        """
        Args:
            image0: ``[B, 3, H0, W0]`` ImageNet-normalised RGB (``oetr.model.inference.normalize_image``).
            image1: ``[B, 3, H1, W1]``, likewise.
            mask0, mask1: ``[B, H, W]`` bool, True on image pixels, which must fill a top-left
                rectangle (padding at the bottom and right); ``None``: nothing padded. Padded pixels
                take no part: a padded image gives the boxes of the unpadded one (BatchNorm in eval
                mode or frozen).
            evidence0, evidence1: with ``conf.evidence``, the ``[B, EVIDENCE_CHANNELS, ceil(H/8),
                ceil(W/8)]`` maps of :func:`oetr.model.evidence.pair_evidence` for these images (zero
                outside each image), when computed beforehand (in a data loader's workers); ``None``:
                computed here.
            swapped: compute ``center{i}_swapped`` (the training loss needs them, inference does not).
        Returns:
            float32 tensors, in input pixels; ``i`` is 0 or 1:
            ``box{i}``: ``[B, 4]`` xyxy, clipped to the image;
            ``center{i}``: ``[B, 2]`` WS-centerness centre ``(x, y)``;
            ``center{i}_swapped``: ``[B, 2]`` the centre in image ``i`` found with the *other*
            image's query (for the symmetric centre-consistency loss; only with ``swapped``);
            ``sides{i}``: ``[B, 4]`` ``(t, l, b, r)`` as fractions of the image height / width;
            ``size{i}``: ``[B, 2]`` image size ``(W, H)`` without the padding;
            ``heatmap{i}``: ``[B, h, w]`` centre probabilities on the grid of the correlated features
            (stride :attr:`stride`: 32 for the presets), 0 on padding.
        """
        evidence = None if evidence0 is None or evidence1 is None else (evidence0, evidence1)
        return self._estimate(image0, image1, mask0, mask1, evidence, swapped)

    def _estimate(self, image0, image1, mask0, mask1, evidence, swapped: bool) -> dict[str, torch.Tensor]:
        """:meth:`forward`, with ``evidence`` the pair's maps, ``None``, or (from :meth:`predict`) a ``Future`` of
        :meth:`_evidence_arrays` already running in the evidence thread."""
        b = image0.shape[0]
        size0, extent0 = check_image(image0, mask0, b, self.stride, "0")
        size1, extent1 = check_image(image1, mask1, b, self.stride, "1")
        (f0, e0), (f1, e1) = self._features(image0, extent0, image1, extent1, evidence)  # [B, C, h, w], [B, 2]
        (h0, w0), (h1, w1) = f0.shape[-2:], f1.shape[-2:]
        pos0 = sine_positional_encoding(h0, w0, self.conf.dim, f0.device)  # [1, N0, C]
        pos1 = sine_positional_encoding(h1, w1, self.conf.dim, f1.device)
        m0 = None if e0 is None else extent_mask(e0, h0, w0).flatten(1)  # [B, N0]
        m1 = None if e1 is None else extent_mask(e1, h1, w1).flatten(1)
        f0, f1 = self.encoder(f0.flatten(2).transpose(1, 2), f1.flatten(2).transpose(1, 2), pos0, pos1, m0, m1)

        q0 = self.decoder(self.query0.expand(b, -1, -1), f0, pos0, m0)  # [B, 1, C]
        q1 = self.decoder(self.query1.expand(b, -1, -1), f1, pos1, m1)
        center0, heatmap0 = self.center_head(f0, q0, (h0, w0), e0)
        center1, heatmap1 = self.center_head(f1, q1, (h1, w1), e1)
        sides0, sides1 = self.box_head(q0), self.box_head(q1)
        out = {
            "box0": clip_to_image(sides_to_xyxy(center0, sides0, size0), size0),
            "box1": clip_to_image(sides_to_xyxy(center1, sides1, size1), size1),
            "center0": center0,
            "center1": center1,
            "sides0": sides0,
            "sides1": sides1,
            "size0": size0,
            "size1": size1,
            "heatmap0": heatmap0,
            "heatmap1": heatmap1,
        }
        if swapped:
            out["center0_swapped"], _ = self.center_head(f0, q1, (h0, w0), e0)
            out["center1_swapped"], _ = self.center_head(f1, q0, (h1, w1), e1)
        return out

    def _features(self, image0, extent0, image1, extent1, evidence=None):
        """Backbone (each image in its own call: as fast as a batch of both on a CPU, with half the peak
        memory), evidence maps, projection and MSF: ``((f0, e0), (f1, e1))``, ``[B, C, h, w]`` and ``[B, 2]``."""
        if self.evidence is None:
            # One image through to its MSF before the other's backbone: the second backbone's full-size maps then
            # start from a smaller heap (paper at 1216x912: peak growth 161-209 MiB against 184-241).
            return tuple(self._project(*self._backbone(x, e)) for x, e in ((image0, extent0), (image1, extent1)))
        pending = evidence if isinstance(evidence, Future) else None
        if evidence is None:
            # OpenCV computes the evidence in a thread of its own while torch runs the backbone; the
            # thread gets numpy images only (torch's inference and autograd modes are per thread).
            shapes = [(-(-x.shape[-2] // CELL), -(-x.shape[-1] // CELL)) for x in (image0, image1)]
            rgb = rgb_uint8(image0, extent0), rgb_uint8(image1, extent1)
            pending = evidence_thread().submit(self._evidence_arrays, *rgb, *shapes)
        (x0, c0), (x1, c1) = self._backbone(image0, extent0), self._backbone(image1, extent1)
        if pending is not None:
            evidence = [torch.from_numpy(m).to(x) for m, x in zip(pending.result(), (image0, image1), strict=True)]
        for x, ev, k in ((x0, evidence[0], 0), (x1, evidence[1], 1)):
            if ev.shape != (x.shape[0], EVIDENCE_CHANNELS, *x.shape[-2:]):
                wanted = [x.shape[0], EVIDENCE_CHANNELS, *x.shape[-2:]]
                raise ValueError(f"evidence{k} must be a {wanted} tensor, got {list(ev.shape)}")
        x0, x1 = torch.cat([x0, evidence[0].to(x0)], dim=1), torch.cat([x1, evidence[1].to(x1)], dim=1)
        return self._project(x0, c0), self._project(x1, c1)

    def _project(self, x, extent):
        """Projection (outside the extent the backbone features and evidence are zero, as padding is) and MSF."""
        if self.conf.downsample:
            return self.msf(self.input_proj(x), strided_extent(extent, self.input_proj[0]))
        return self.msf(self.input_proj(x), extent)

    def _backbone(self, image, extent):
        if _layout_probe(self.backbone).is_contiguous(memory_format=torch.channels_last):
            # model.to(memory_format=torch.channels_last): feed the convolutions what they expect
            # (on CPU, bf16 convolutions are several times faster this way).
            image = image.contiguous(memory_format=torch.channels_last)
        return self.backbone(image, extent)

    def _evidence_maps(self, image0, extent0, image1, extent1, shape0, shape1):
        """``[B, EVIDENCE_CHANNELS, h, w]`` evidence of each pair of the batch, from its valid pixels only."""
        maps = self._evidence_arrays(rgb_uint8(image0, extent0), rgb_uint8(image1, extent1), shape0, shape1)
        return torch.from_numpy(maps[0]).to(image0), torch.from_numpy(maps[1]).to(image1)

    def _rgb_evidence(self, first: tuple, second: Future) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_evidence_arrays` of the unpadded images of :func:`oetr.model.inference.network_rgb` (the first
        one's result and a ``Future`` of the second one's, done where this runs after it in the same thread)."""
        rgb0, rgb1 = first[0], second.result()[0]
        cells0, cells1 = ((-(-x.shape[0] // CELL), -(-x.shape[1] // CELL)) for x in (rgb0, rgb1))
        return self._evidence_arrays([rgb0], [rgb1], cells0, cells1)

    def _evidence_arrays(self, rgb0, rgb1, shape0, shape1) -> tuple[np.ndarray, np.ndarray]:
        """The evidence of lists of ``(h, w, 3)`` uint8 images as ``float32 [B, EVIDENCE_CHANNELS, *shape]``
        arrays (zero beyond each image's cells). Numpy and OpenCV only: it runs in the evidence thread."""
        maps0 = np.zeros((len(rgb0), EVIDENCE_CHANNELS, *shape0), np.float32)
        maps1 = np.zeros((len(rgb1), EVIDENCE_CHANNELS, *shape1), np.float32)
        for b, (image0, image1) in enumerate(zip(rgb0, rgb1, strict=True)):
            m0, m1 = self.evidence(image0, image1)
            maps0[b, :, : m0.shape[1], : m0.shape[2]] = m0.numpy()
            maps1[b, :, : m1.shape[1], : m1.shape[2]] = m1.numpy()
        return maps0, maps1

    @torch.inference_mode()
    def predict(
        self,
        image0: np.ndarray,
        image1: np.ndarray,
        color: str = "rgb",
        long_side: int | None = None,
        threads: int | None = None,
    ) -> dict[str, np.ndarray]:
        """Overlap boxes of two numpy images, in each image's original pixels.

        Args:
            image0, image1: ``uint8`` ``(H, W, 3)`` images in ``color`` order (``"rgb"`` or
                ``"bgr"``, e.g. from ``cv2.imread``); grey and 4-channel images are accepted (see
                :mod:`oetr.model.inference`). Each side must be at least 32 px.
            long_side: resize so that the long side has this many pixels (default: the config's).
            threads: torch intra-op threads for this call (see :func:`oetr.model.inference.torch_threads`).
                Default: 1 on a CPU for a network with correspondence evidence (the evidence runs in
                OpenCV beside the backbone; more torch threads wait for it: 125 vs 160-175 ms per
                640x480 pair on 2 cores), torch's setting otherwise.
        Returns:
            ``{"box0": (4,), "box1": (4,)}`` float64 xyxy boxes inside the original images.

        On a CPU, the network's weights are switched to channels-last memory format at the first call
        (same values; faster convolutions; MSF kernels of 16 excepted, which are faster in the default one).
        Raises:
            TypeError / ValueError: an input that is not a usable image (message says why).
        """
        long_side = long_side or self.conf.long_side
        device = next(self.parameters()).device
        if device.type == "cpu" and threads is None and self.evidence is not None:
            threads = 1
        with self._predicting():
            # The second image is resized in the evidence thread while this one resizes the first (OpenCV
            # releases the GIL): 8 ms each for 12-megapixel photos. Unpadded: a padded image gives exactly the
            # same boxes, and the masks would only cost time.
            second = evidence_thread().submit(inference.network_rgb, image1, long_side, self.stride, color)
            first = inference.network_rgb(image0, long_side, self.stride, color)
            # The evidence starts from these pixels as soon as the second image is resized, in the same thread.
            evidence = None if self.evidence is None else evidence_thread().submit(self._rgb_evidence, first, second)
            with inference.torch_threads(threads):  # the normalisation too: a 1 ms op can take 30 in the trap
                p0, p1 = (inference.prepare_rgb(*x, self.stride, pad=False) for x in (first, second.result()))
                x0, x1 = p0.tensor[None].to(device), p1.tensor[None].to(device)
                out = self._estimate(x0, x1, None, None, evidence, swapped=False)
        return {
            "box0": p0.to_original(out["box0"][0].cpu().numpy()),
            "box1": p1.to_original(out["box1"][0].cpu().numpy()),
        }

    @contextmanager
    def _predicting(self) -> Iterator[None]:
        """What every ``predict`` runs in: eval mode (the caller's mode restored after), and on a CPU the weights
        channels-last (:meth:`_to_channels_last`)."""
        if next(self.parameters()).device.type == "cpu":
            with torch.inference_mode(False):  # weights made here must stay usable for training
                self._to_channels_last()
        was_training = self.training
        self.eval()
        try:
            yield
        finally:
            self.train(was_training)

    def _to_channels_last(self) -> None:
        """Store the convolution weights channels-last (values unchanged), once: on a CPU the backbones
        run faster so than in the default layout, which the official code uses (``bench/model.py``); the MSF
        branches each in the layout they run fastest in (:meth:`MultiScaleFeatures.use_cpu_layouts`)."""
        if not _layout_probe(self.backbone).is_contiguous(memory_format=torch.channels_last):
            self.to(memory_format=torch.channels_last)
            self.msf.use_cpu_layouts()

    def save_checkpoint(self, path: str | Path) -> None:
        """Write ``{"oetr_config", "state_dict"}`` (see :mod:`oetr.model.checkpoint`) to ``path``."""
        write_checkpoint(path, self.conf.to_dict(), self.state_dict())

    @classmethod
    def pretrained(cls, map_location: str | torch.device = "cpu") -> OETR:
        """The ``lite`` model shipped inside the package (``oetr/weights/``, see its model card), in eval mode.

        Raises:
            oetr.model.checkpoint.CheckpointError: the package was installed without its weights.
        """
        return cls.from_checkpoint(SHIPPED_WEIGHTS, map_location)

    @classmethod
    def from_checkpoint(cls, path: str | Path, map_location: str | torch.device = "cpu") -> OETR:
        """Load a checkpoint written by :meth:`save_checkpoint` or by training (Lightning).

        Loads with ``weights_only=True``; returns the model in eval mode. Nothing is allocated before
        the config and the weights are checked (:mod:`oetr.model.checkpoint`).

        Raises:
            oetr.model.checkpoint.CheckpointError: a missing file, or one that is not an OETR checkpoint: a
                config out of bounds, weights that do not fit it or are not finite.
        """
        config, state = read_checkpoint(path, map_location)
        conf = checkpoint_config(path, config)
        try:
            with torch.device("meta"):  # shapes without storage
                skeleton = cls(conf)
        except (ValueError, RuntimeError) as e:  # a relation between fields that the config's checks miss
            raise CheckpointError(path, f"bad 'oetr_config': {e}") from e
        check_weights(skeleton, state, path)
        model = cls(conf)
        load_weights(model, state, path)
        return model.to(map_location).eval()


# Architecture -> the network built on OETR in a module of its own, which adds itself (it imports this module).
NETWORKS: dict[str, type[OETR]] = {}


def _layout_probe(module: nn.Module) -> torch.Tensor:
    """The weight of the first convolution in ``module`` whose memory format is observable (more than one
    input channel per group and a kernel wider than 1x1: other weights are contiguous in both layouts)."""
    return next(m.weight for m in module.modules() if isinstance(m, nn.Conv2d) and min(m.weight.shape[1:]) > 1)
