"""Stage 2, image features: ResNet-50 backbone and FPN (paper §3.2, §4.1); EfficientNet-Lite0 for CPUs.

§3.2 extracts 2D features F^2D_t from every RGB image I_t "using ResNet-50 backbone";
§4.1 says that "the features in the 3rd stage will be taken by FPN to produce a feature
map whose size is 1/16 of the input image size" with feature dimension d = 128. So::

    images   (B, 3, H, W)           float, ImageNet-normalised RGB (`normalize_images`)
    stem     conv 7x7 /2, BN, ReLU, max-pool 3x3 /2         (B, 64, H/4, W/4)
    layer1   3 bottlenecks                                  (B, 256, H/4, W/4)
    layer2   4 bottlenecks, the first with stride 2         (B, 512, H/8, W/8)
    layer3   6 bottlenecks, the first with stride 2         (B, 1024, H/16, W/16)
    FPN      lateral 1x1 conv 1024 -> d, output 3x3 conv    (B, d, H/16, W/16)

Every stride-2 step (7x7 conv with padding 3, 3x3 max-pool and 3x3 convs with padding 1,
1x1 shortcut convs) maps a size n to floor((n - 1) / 2) + 1 = ceil(n / 2), so the feature
map is ceil(H / 16) x ceil(W / 16): the 370 x 1220 KITTI crop gives 24 x 77.

ResNet's layer4 (stride 32) is never built: VoxFormer reads layer3 only. The release
builds layer4 anyway, which is why the paper's parameter count includes it (≈ 15 M).
With one input level, mmdet's FPN has no top-down path: it is a 1x1 lateral conv and a
3x3 output conv, both with bias and without norm or activation (`lateral_conv` and
`fpn_conv` here are mmdet's `lateral_convs.0.conv` and `fpn_convs.0.conv`).

The trunk follows torchvision's ResNet (the "v1.5" layout: a bottleneck strides in its
3x3 conv, not its first 1x1) with torchvision's module names, so a torchvision ImageNet
state dict that a user has on disk loads directly (`load_torchvision_state_dict`; nothing
is ever downloaded)::

    state_dict = torch.load("resnet50-0676ba61.pth", weights_only=True)
    result = load_torchvision_state_dict(backbone.resnet, state_dict)

or, equivalently, `ImageBackboneConfig.paper(pretrained="resnet50-0676ba61.pth")`. The
release loads "resnet50-19c8e357.pth", an older file of torchvision's ResNet-50 ImageNet
weights; it loads the same way. Depths 18 and 34 (BasicBlock, layer3 with 256 channels)
are here for small experiments.

Like the release, the paper preset keeps the pretrained statistics: the stem and layer1
are frozen (`frozen_stages=1`), every BatchNorm runs in eval mode even while training
(`norm_eval`) and BatchNorm weights and biases are not trained (`freeze_norm`).

On a CPU, `ImageBackboneConfig.lite0` swaps the ResNet trunk for EfficientNet-Lite0's stride-16
trunk (`voxformer_edu.efficientnet`: ImageNet weights from a PyPI package, 112 channels on the
same 24 x 77 grid, 0.70 M parameters), frozen with its BatchNorm statistics, and the same FPN to
d. A frozen trunk's output depends on the image alone, so training keeps it per image
(`FeatureCache`, `ImageBackbone.cache_features`): each image goes through the trunk once per
run, and a step runs only the FPN. With its last stage fine-tuned (`frozen_stages=4`) the cache
keeps the frozen blocks' output instead, and a step runs blocks 8..10 and the FPN.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn

from voxformer_edu.efficientnet import LITE0_STAGES, LITE0_TRUNK_STAGES, EfficientNetLite0, efficientnet_lite0

__all__ = [
    "IMAGENET_MEAN", "IMAGENET_STD", "STRIDE", "ImageBackboneConfig", "normalize_images", "conv3x3", "conv1x1",
    "BasicBlock", "Bottleneck", "RESNET_LAYOUTS", "ResNet", "FPN", "ImageBackbone", "LoadResult",
    "load_torchvision_state_dict", "ARCHITECTURES", "IMAGENET", "Lite0Trunk", "FeatureCache", "EfficientNetLite0",
    "efficientnet_lite0",
]

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # per-channel RGB mean of ImageNet, in [0, 1] (torchvision's convention)
IMAGENET_STD = (0.229, 0.224, 0.225)  # per-channel RGB standard deviation of ImageNet, in [0, 1]
STRIDE = 16  # total stride of layer3, the only stage VoxFormer reads (and of Lite0's trunk)
ARCHITECTURES = ("resnet", "efficientnet-lite0")  # the trunks of `ImageBackboneConfig.architecture`
IMAGENET = "imagenet"  # `pretrained` of the Lite0 trunk: the ImageNet weights of the installed PyPI package


@dataclass
class ImageBackboneConfig:
    architecture: str = "resnet"  # the trunk: "resnet" (depth, base_width) or "efficientnet-lite0" (stride 16, 112 ch)
    depth: int = 50  # ResNet depth: 18 or 34 (BasicBlock) or 50 (Bottleneck)
    base_width: int = 64  # stem channels; stage s (1..3) has base_width·2^(s-1) planes; only 64 loads torchvision
    out_channels: int = 128  # d, channels of the FPN output
    frozen_stages: int = 1  # -1 nothing frozen, 0 the stem, s the stem and stages 1..s (ResNet: 1..3, layer s;
    # Lite0: 1..5, the rows of LITE0_STAGES to stride 16; 5 freezes the whole trunk)
    norm_eval: bool = True  # every BatchNorm in eval mode (running statistics, no updates) even in training
    freeze_norm: bool = True  # BatchNorm weights and biases get no gradient (the release's requires_grad=False)
    zero_init_residual: bool = False  # last BN of each block starts at weight 0: every block starts as its shortcut
    pretrained: str | None = None  # ResNet: local path of a torchvision state dict (.pth); Lite0: IMAGENET, the
    # packaged ImageNet weights; None: random init (a checkpoint stores None: its file holds the weights)

    @classmethod
    def paper(cls, pretrained: str | None = None) -> "ImageBackboneConfig":
        """ResNet-50 to layer3, FPN to d = 128, frozen like the release.

        The freezing assumes ImageNet weights: pass `pretrained` (for example
        "resnet50-0676ba61.pth"), or train from scratch with frozen_stages=-1,
        norm_eval=False, freeze_norm=False.
        """
        return cls(pretrained=pretrained)

    @classmethod
    def tiny(cls) -> "ImageBackboneConfig":
        """ResNet-18 at a quarter of the width, d = 32, everything trainable: fast on a CPU.

        Narrow widths cannot load torchvision weights, so nothing is frozen and BatchNorm
        trains normally.
        """
        return cls(depth=18, base_width=16, out_channels=32, frozen_stages=-1, norm_eval=False, freeze_norm=False)

    @classmethod
    def lite0(cls, out_channels: int = 32, frozen_stages: int = LITE0_TRUNK_STAGES) -> "ImageBackboneConfig":
        """EfficientNet-Lite0's ImageNet trunk to stride 16, frozen with its statistics (the
        release's frozen, norm-eval ResNet, all of it): the CPU presets' image side.

        Args:
            out_channels: d, the FPN's output channels.
            frozen_stages: 5 (all of the trunk), or 4 to fine-tune its last stage (blocks
                8..10); either way training keeps the frozen stages' output per image
                (`FeatureCache`).
        """
        return cls(architecture="efficientnet-lite0", out_channels=out_channels, frozen_stages=frozen_stages,
                   pretrained=IMAGENET)


def normalize_images(images: torch.Tensor | np.ndarray) -> torch.Tensor:
    """uint8 RGB images, channels last -> float32 ImageNet-normalised images, channels first.

    Args:
        images: uint8 Tensor or array of shape (..., H, W, 3) giving RGB pixel values in
            0..255, e.g. a data batch (B, T, H, W, 3) or one image (H, W, 3).

    Returns:
        float32 Tensor of shape (..., 3, H, W) giving (pixel / 255 - mean) / std per channel
        with ImageNet's mean and std (torchvision's convention, which its weights expect),
        on the input's device. Flatten leading dims to (B·T, 3, H, W) for `ImageBackbone`.
    """
    images = torch.as_tensor(images)
    if images.dtype != torch.uint8 or images.ndim < 3 or images.shape[-1] != 3:
        raise ValueError(
            "normalize_images: expected uint8 RGB images of shape (..., H, W, 3), "
            f"got {images.dtype} {tuple(images.shape)}"
        )
    mean = torch.tensor(IMAGENET_MEAN, device=images.device).view(3, 1, 1)  # (3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=images.device).view(3, 1, 1)  # (3, 1, 1)
    x = images.movedim(-1, -3).float() / 255.0  # (..., 3, H, W)
    return (x - mean) / std


def conv3x3(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """3x3 convolution with padding 1 and no bias (a BatchNorm follows)."""
    return nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)


def conv1x1(in_channels: int, out_channels: int, stride: int = 1) -> nn.Conv2d:
    """1x1 convolution without bias (a BatchNorm follows)."""
    return nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """ResNet-18/34 block: two 3x3 convs, the first with the stride, plus a shortcut."""

    expansion = 1  # output channels = planes · expansion

    def __init__(self, in_channels: int, planes: int, stride: int, downsample: nn.Module | None):
        super().__init__()
        self.conv1 = conv3x3(in_channels, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample  # 1x1 conv + BN when the shape changes, else None (identity)

    @property
    def last_bn(self) -> nn.BatchNorm2d:
        """The BatchNorm that ends the residual branch (zero-initialised by zero_init_residual)."""
        return self.bn2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, planes, ceil(H / stride), ceil(W / stride))."""
        # 1. Shortcut: identity, or a strided 1x1 conv when the shape changes.
        shortcut = x if self.downsample is None else self.downsample(x)
        # 2. Residual: 3x3 conv (strided), BN, ReLU, 3x3 conv, BN.
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        # 3. Sum, then ReLU.
        return self.relu(y + shortcut)


class Bottleneck(nn.Module):
    """ResNet-50 block: 1x1 reduce, 3x3 (with the stride, torchvision's v1.5), 1x1 expand x4."""

    expansion = 4  # output channels = planes · expansion

    def __init__(self, in_channels: int, planes: int, stride: int, downsample: nn.Module | None):
        super().__init__()
        self.conv1 = conv1x1(in_channels, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample  # 1x1 conv + BN when the shape changes, else None (identity)

    @property
    def last_bn(self) -> nn.BatchNorm2d:
        """The BatchNorm that ends the residual branch (zero-initialised by zero_init_residual)."""
        return self.bn3

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C_in, H, W) -> (B, 4·planes, ceil(H / stride), ceil(W / stride))."""
        # 1. Shortcut: identity, or a strided 1x1 conv when the shape changes.
        shortcut = x if self.downsample is None else self.downsample(x)
        # 2. Residual: 1x1 reduce, 3x3 (strided), 1x1 expand, each with BN.
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        # 3. Sum, then ReLU.
        return self.relu(y + shortcut)


# depth -> (block, number of blocks in layer1, layer2, layer3); layer4 is never built.
RESNET_LAYOUTS = {
    18: (BasicBlock, (2, 2, 2)),
    34: (BasicBlock, (3, 4, 6)),
    50: (Bottleneck, (3, 4, 6)),
}


class FrozenStages:
    """mmdet's freezing for a trunk of stages: the frozen stages (`frozen_modules`) have no
    gradients and stay in eval mode; with `norm_eval` every BatchNorm stays in eval mode
    whenever the model trains; with `freeze_norm` no BatchNorm weight or bias is trained.
    Mixed into an nn.Module that sets `frozen_stages` and `norm_eval`."""

    STAGE_STRIDES: tuple[int, ...]  # total stride of the output of stage 0 (the stem), 1, 2, ...

    def stage_modules(self) -> list[list[nn.Module]]:
        """The modules with weights of stage 0 (the stem), 1, 2, ..."""
        raise NotImplementedError

    def frozen_modules(self) -> list[nn.Module]:
        """The modules of stages 0..s for frozen_stages = s; empty for -1."""
        return [module for stage in self.stage_modules()[: self.frozen_stages + 1] for module in stage]

    def run_stages(self, x: torch.Tensor, first: int, stop: int) -> torch.Tensor:
        """Stages first..stop-1 (0 the stem) on x, the output of stage first-1 (the
        normalised images for first = 0)."""
        raise NotImplementedError

    @property
    def cacheable(self) -> bool:
        """The frozen stages reach stride 16: their output, a function of the image alone
        (frozen modules stay in eval mode), is small enough to keep per image (`FeatureCache`)."""
        return self.frozen_stages >= 0 and self.STAGE_STRIDES[self.frozen_stages] == STRIDE

    def frozen_part(self, images: torch.Tensor) -> torch.Tensor:
        """The frozen stages: normalised images (B, 3, H, W) -> their output (the images
        themselves when nothing is frozen)."""
        return self.run_stages(images, 0, self.frozen_stages + 1)

    def trained_part(self, x: torch.Tensor) -> torch.Tensor:
        """The stages after the frozen ones, on `frozen_part`'s output: trunk(images) =
        trained_part(frozen_part(images)) (x itself when everything is frozen)."""
        return self.run_stages(x, self.frozen_stages + 1, len(self.STAGE_STRIDES))

    def _freeze(self, freeze_norm: bool) -> None:
        """Turn off gradients of the frozen stages and, with `freeze_norm`, of every BatchNorm."""
        for module in self.frozen_modules():
            module.requires_grad_(False)
        if freeze_norm:
            for module in self.modules():
                if isinstance(module, nn.BatchNorm2d):
                    module.requires_grad_(False)

    def train(self, mode: bool = True):
        """Set training mode, but keep frozen stages (and, with norm_eval, every BatchNorm) in eval."""
        super().train(mode)
        for module in self.frozen_modules():
            module.eval()
        if mode and self.norm_eval:
            for module in self.modules():
                if isinstance(module, nn.BatchNorm2d):
                    module.eval()
        return self

    @property
    def fully_frozen(self) -> bool:
        """No parameter trains and no BatchNorm updates its statistics in training mode: the
        output is a function of the input alone (what `FeatureCache` relies on)."""
        if any(p.requires_grad for p in self.parameters()):
            return False
        was = self.training
        self.train(True)
        updating = any(m.training for m in self.modules() if isinstance(m, nn.BatchNorm2d))
        self.train(was)
        return not updating


class ResNet(FrozenStages, nn.Module):
    """torchvision's ResNet up to layer3 (stride 16), with its module names; no layer4, no fc.

    Freezing follows mmdet's ResNet (`FrozenStages`).
    """

    STAGE_STRIDES = (4, 4, 8, 16)  # stem, layer1, layer2, layer3

    def __init__(self, config: ImageBackboneConfig):
        super().__init__()
        if config.depth not in RESNET_LAYOUTS:
            raise ValueError(f"ImageBackboneConfig: depth must be one of {sorted(RESNET_LAYOUTS)}, got {config.depth}")
        if not -1 <= config.frozen_stages <= 3:
            raise ValueError(f"ImageBackboneConfig: frozen_stages must be in -1..3, got {config.frozen_stages}")
        if config.base_width < 1:
            raise ValueError(f"ImageBackboneConfig: base_width must be positive, got {config.base_width}")
        block, n_blocks = RESNET_LAYOUTS[config.depth]
        width = config.base_width
        self.frozen_stages = config.frozen_stages
        self.norm_eval = config.norm_eval
        # Stem: 7x7 conv /2 and 3x3 max-pool /2.
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        # Three stages; the first block of layer2 and layer3 halves the resolution.
        self.in_channels = width
        self.layer1 = self._make_layer(block, width, n_blocks[0], stride=1)
        self.layer2 = self._make_layer(block, 2 * width, n_blocks[1], stride=2)
        self.layer3 = self._make_layer(block, 4 * width, n_blocks[2], stride=2)
        self.out_channels = self.in_channels  # 4·width·expansion: 1024 for ResNet-50, 256 for 18/34
        self._init_weights(config.zero_init_residual)
        self._freeze(config.freeze_norm)
        self.train()

    def _make_layer(self, block: type[nn.Module], planes: int, n_blocks: int, stride: int) -> nn.Sequential:
        """One stage: a first block that may change resolution and width, then n_blocks - 1 more."""
        out_channels = planes * block.expansion
        downsample = None
        if stride != 1 or self.in_channels != out_channels:
            downsample = nn.Sequential(conv1x1(self.in_channels, out_channels, stride), nn.BatchNorm2d(out_channels))
        blocks = [block(self.in_channels, planes, stride, downsample)]
        blocks += [block(out_channels, planes, 1, None) for _ in range(n_blocks - 1)]
        self.in_channels = out_channels
        return nn.Sequential(*blocks)

    def _init_weights(self, zero_init_residual: bool) -> None:
        """He-normal convolutions (fan-out, ReLU), BatchNorm as identity (weight 1, bias 0).

        With `zero_init_residual` the last BatchNorm of every block starts at weight 0, so
        the residual branch outputs 0 and each block starts as relu(shortcut) (Goyal et al.,
        2017; torchvision's option of the same name). Loaded weights overwrite all of this.
        """
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        if zero_init_residual:
            for module in self.modules():
                if isinstance(module, (BasicBlock, Bottleneck)):
                    nn.init.zeros_(module.last_bn.weight)

    def stage_modules(self) -> list[list[nn.Module]]:
        """The stem (stage 0) and layer1, layer2, layer3."""
        return [[self.conv1, self.bn1], [self.layer1], [self.layer2], [self.layer3]]

    def run_stages(self, x: torch.Tensor, first: int, stop: int) -> torch.Tensor:
        """Stages first..stop-1 of the stem, layer1, layer2 and layer3 (`FrozenStages`).

        In the shape comments w = base_width, e = block expansion (1 or 4) and sizes round up.
        """
        stages = (
            lambda x: self.maxpool(self.relu(self.bn1(self.conv1(x)))),  # 0. stem, 7x7 conv /2, max-pool /2: (B, w, H/4, W/4)
            self.layer1,  # 1. stride 4: (B, w·e, H/4, W/4)
            self.layer2,  # 2. stride 8: (B, 2w·e, H/8, W/8)
            self.layer3,  # 3. stride 16: (B, 4w·e, H/16, W/16)
        )
        for stage in stages[first:stop]:
            x = stage(x)
        return x

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) normalised images -> layer3 features (B, out_channels, ceil(H/16), ceil(W/16))."""
        return self.run_stages(images, 0, len(self.STAGE_STRIDES))


class Lite0Trunk(FrozenStages, EfficientNetLite0):
    """EfficientNet-Lite0 to stride 16 (`EfficientNetLite0(head=False)`) as VoxFormer's trunk:
    `forward` is `features`, (B, 3, H, W) -> (B, 112, ceil(H / 16), ceil(W / 16)), and stages
    freeze like ResNet's (stage 0 the stem, stage s the blocks of row s of LITE0_STAGES)."""

    STAGE_STRIDES = (2, 2, 4, 8, 16, 16)  # the stem, then the rows of LITE0_STAGES to block 10

    def __init__(self, config: "ImageBackboneConfig"):
        super().__init__(head=False)
        if not -1 <= config.frozen_stages <= LITE0_TRUNK_STAGES:
            raise ValueError(f"ImageBackboneConfig: frozen_stages must be in -1..{LITE0_TRUNK_STAGES} for "
                             f"efficientnet-lite0, got {config.frozen_stages}")
        if config.pretrained not in (None, IMAGENET):
            raise ValueError(f"ImageBackboneConfig: efficientnet-lite0 loads pretrained={IMAGENET!r} (the packaged "
                             f"ImageNet weights) or None, got {config.pretrained!r}")
        if config.pretrained == IMAGENET:
            self.load_state_dict(efficientnet_lite0(pretrained=True, head=False).state_dict())
        self.frozen_stages = config.frozen_stages
        self.norm_eval = config.norm_eval
        self._freeze(config.freeze_norm)
        self.train()

    def stage_modules(self) -> list[list[nn.Module]]:
        """The modules of stage 0 (the stem) and of stages 1..5 (the blocks of each row)."""
        first = [0]
        for *_, repeats in LITE0_STAGES[:LITE0_TRUNK_STAGES]:
            first.append(first[-1] + repeats)  # first block of each stage: 0, 1, 3, 5, 8, (11)
        return [[self._conv_stem, self._bn0]] + [list(self._blocks[a:b]) for a, b in zip(first, first[1:])]

    def run_stages(self, x: torch.Tensor, first: int, stop: int) -> torch.Tensor:
        """Stages first..stop-1 of the stem and the five rows (`FrozenStages`); `features`
        runs all six."""
        for s, modules in enumerate(self.stage_modules()[first:stop], start=first):
            if s == 0:
                x = self.relu6(self._bn0(self._conv_stem(x)))  # (B, 32, H/2, W/2)
            else:
                for block in modules:
                    x = block(x)  # (B, channels of row s, H / STAGE_STRIDES[s], W / STAGE_STRIDES[s])
        return x

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """`features`: (B, 3, H, W) normalised images -> (B, 112, ceil(H / 16), ceil(W / 16))."""
        return self.features(images)


class FeatureCache:
    """The output of the trunk's frozen stages (`FrozenStages.frozen_part`) for every image
    seen before: all of the trunk when it is frozen, or blocks 0..7 of Lite0 when its last
    stage is fine-tuned.

    Keyed by the image's bytes, its shape and a digest of the frozen stages' weights, so
    that an image goes through them once per run however often it is drawn, and a cache
    cannot serve features of other weights. Entries live in CPU memory as float32: per KITTI
    crop 828 KiB for the whole Lite0 trunk (112 x 24 x 77) or 578 KiB for blocks 0..7
    (80 x 24 x 77), about 330 or 230 MiB for 400 training frames, five times that for
    VoxFormer-T's five images per frame.
    """

    def __init__(self, trunk: FrozenStages):
        digest = hashlib.blake2b(digest_size=16)
        for i, module in enumerate(trunk.frozen_modules()):
            for name, tensor in module.state_dict().items():
                digest.update(f"{i}.{name}".encode())
                digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        self.weights = digest.digest()  # the frozen weights the entries were computed with
        self.entries: dict[bytes, torch.Tensor] = {}
        self.hits = 0  # images served from the cache
        self.misses = 0  # images that went through the trunk

    def key(self, image: torch.Tensor) -> bytes:
        """The key of one uint8 (H, W, 3) image: a digest of the weights, the shape and the pixels."""
        digest = hashlib.blake2b(self.weights, digest_size=16)
        digest.update(str(tuple(image.shape)).encode())
        digest.update(image.cpu().contiguous().numpy().tobytes())
        return digest.digest()

    def __len__(self) -> int:
        return len(self.entries)


class FPN(nn.Module):
    """mmdet's FPN with a single input level: lateral 1x1 conv to d, then a 3x3 output conv."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.lateral_conv = nn.Conv2d(in_channels, out_channels, 1)
        self.fpn_conv = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        for conv in (self.lateral_conv, self.fpn_conv):
            # Xavier-uniform like mmdet's FPN: no ReLU follows these convs.
            nn.init.xavier_uniform_(conv.weight)
            nn.init.zeros_(conv.bias)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """(B, C_in, Hf, Wf) -> (B, d, Hf, Wf)."""
        # 1. Lateral: project the channels to d.
        lateral = self.lateral_conv(features)  # (B, d, Hf, Wf)
        # 2. Output conv: smooth over 3x3 neighbourhoods.
        return self.fpn_conv(lateral)  # (B, d, Hf, Wf)


class ImageBackbone(nn.Module):
    """F^2D: normalised images -> trunk (ResNet to layer3, or Lite0 to stride 16) -> FPN,
    (B, 3, H, W) -> (B, d, ceil(H/16), ceil(W/16))."""

    def __init__(self, config: ImageBackboneConfig):
        super().__init__()
        if config.architecture not in ARCHITECTURES:
            raise ValueError(f"ImageBackboneConfig: architecture must be one of {ARCHITECTURES}, got {config.architecture!r}")
        self.config = config
        if config.architecture == "resnet":
            self.resnet = ResNet(config)
            if config.pretrained is not None:
                self._load_pretrained(config.pretrained)
        else:
            self.lite0 = Lite0Trunk(config)
        self.fpn = FPN(self.trunk.out_channels, config.out_channels)
        self.out_channels = config.out_channels
        self.feature_cache: FeatureCache | None = None  # set by `cache_features` (not part of the state dict)

    @property
    def trunk(self) -> nn.Module:
        """The trunk before the FPN: `resnet` (a `ResNet`) or `lite0` (a `Lite0Trunk`)."""
        return self.resnet if self.config.architecture == "resnet" else self.lite0

    def _load_pretrained(self, path: str) -> None:
        """Load torchvision weights from a local file into the trunk; every trunk key must be there."""
        if self.config.base_width != 64:
            raise ValueError(
                f"ImageBackboneConfig: torchvision weights need base_width=64, got {self.config.base_width}"
            )
        state_dict = torch.load(path, map_location="cpu", weights_only=True)
        result = load_torchvision_state_dict(self.resnet, state_dict)
        if result.missing or result.unexpected:
            raise ValueError(
                f"{path} is not a torchvision ResNet-{self.config.depth} state dict: "
                f"missing {result.missing[:5]}, unexpected {result.unexpected[:5]}"
            )

    @staticmethod
    def feature_size(height: int, width: int) -> tuple[int, int]:
        """(Hf, Wf) = (ceil(H / 16), ceil(W / 16)) of the features of an H x W image: (24, 77) for 370 x 1220."""
        return math.ceil(height / STRIDE), math.ceil(width / STRIDE)

    def cache_features(self) -> FeatureCache:
        """Keep the output of the trunk's frozen stages per image from now on (`encode`); the
        frozen stages must reach stride 16 (`FrozenStages.cacheable`).

        Raises:
            ValueError: the frozen stages end before stride 16 (or nothing is frozen).
        """
        if not self.trunk.cacheable:
            raise ValueError(f"ImageBackbone.cache_features: frozen_stages={self.trunk.frozen_stages} ends before "
                             "stride 16; earlier stages' outputs are too large to keep per image and cannot be cached")
        self.feature_cache = FeatureCache(self.trunk)
        return self.feature_cache

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Image features for the deformable cross-attention.

        Args:
            images: float Tensor of shape (B, 3, H, W) giving RGB images normalised with
                ImageNet's mean and std (`normalize_images`); several frames per sample go
                in as B·T images.

        Returns:
            Tensor of shape (B, d, Hf, Wf) = (B, d, ceil(H / 16), ceil(W / 16)) giving the
            stride-16 feature map F^2D (24 x 77 for a 370 x 1220 image).
        """
        if images.ndim != 4 or images.shape[1] != 3 or not images.is_floating_point():
            raise ValueError(
                "ImageBackbone: expected float images of shape (B, 3, H, W), "
                f"got {images.dtype} {tuple(images.shape)}; "
                "uint8 (..., H, W, 3) images go through normalize_images first"
            )
        # 1. Trunk to stride 16.
        features = self.trunk(images)  # (B, C3, Hf, Wf)
        # 2. FPN: one level, C3 -> d channels.
        return self.fpn(features)  # (B, d, Hf, Wf)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """`forward` on uint8 images, through the feature cache when there is one.

        Args:
            images: uint8 Tensor of shape (..., H, W, 3) giving RGB images, e.g. a batch of
                samples' frames (B, T, H, W, 3).

        Returns:
            Tensor of shape (N, d, ceil(H / 16), ceil(W / 16)), N the product of the leading
            sizes (B·T), as `forward` of the normalised images; with a cache, the trunk runs
            only on the images it has not seen, its trained stages on all (the same
            features up to rounding).
        """
        H, W = images.shape[-3:-1]
        cache = self.feature_cache
        if cache is None:
            return self(normalize_images(images).reshape(-1, 3, H, W))  # (N, d, Hf, Wf)
        # 1. Frozen stages' output: the cached one, and the rest computed in one batch and kept.
        images = images.reshape(-1, H, W, 3)  # (N, H, W, 3)
        keys = [cache.key(image) for image in images]
        first = {}  # key -> index of its first image, for the images not seen before
        for i, key in enumerate(keys):
            if key not in cache.entries:
                first.setdefault(key, i)
        if first:
            with torch.no_grad():
                computed = self.trunk.frozen_part(normalize_images(images[list(first.values())]))  # (N_new, C, Hf, Wf)
            cache.entries.update(zip(first, computed.cpu()))
        cache.hits, cache.misses = cache.hits + len(keys) - len(first), cache.misses + len(first)
        frozen = torch.stack([cache.entries[key] for key in keys]).to(images.device)  # (N, C, Hf, Wf)
        # 2. The trained stages (none when the trunk is frozen): C -> C3 channels.
        features = self.trunk.trained_part(frozen)  # (N, C3, Hf, Wf)
        # 3. FPN: one level, C3 -> d channels.
        return self.fpn(features)  # (N, d, Hf, Wf)


class LoadResult(NamedTuple):
    """What `load_torchvision_state_dict` did with the keys (all sorted)."""

    missing: list[str]  # keys of the model that the state dict lacks (left as they were)
    unexpected: list[str]  # keys of the state dict that the model lacks, other than layer4 / fc
    skipped: list[str]  # layer4.* and fc.* keys: parts of torchvision's ResNet that VoxFormer never builds


def load_torchvision_state_dict(model: ResNet, state_dict: Mapping[str, torch.Tensor]) -> LoadResult:
    """Copy a torchvision ResNet state dict into our trunk, skipping layer4 and fc.

    Args:
        model: the `ResNet` trunk (e.g. `ImageBackbone(...).resnet`) of the same depth as the
            weights and base_width 64.
        state_dict: mapping from torchvision's parameter and buffer names (conv1.weight,
            layer1.0.bn1.running_mean, layer2.0.downsample.0.weight, ...) to tensors, as
            `torch.load("resnet50-0676ba61.pth", weights_only=True)` gives it. Files from
            before num_batches_tracked existed load too (the model keeps its own count).

    Returns:
        LoadResult (missing, unexpected, skipped): lists of key names, see `LoadResult`.
        Keys in both are copied; requires_grad and the frozen / eval state are kept.

    Raises:
        ValueError when a shared key has a different shape (wrong depth or base_width).
    """
    if not isinstance(model, ResNet):
        raise TypeError(f"load_torchvision_state_dict: model must be a ResNet trunk, got {type(model).__name__}")
    own = model.state_dict()
    skipped = sorted(k for k in state_dict if k.startswith(("layer4.", "fc.")))
    kept = {k: v for k, v in state_dict.items() if not k.startswith(("layer4.", "fc."))}
    mismatched = [
        f"{k}: model {tuple(own[k].shape)}, state dict {tuple(v.shape)}"
        for k, v in kept.items()
        if k in own and own[k].shape != v.shape
    ]
    if mismatched:
        raise ValueError(
            "load_torchvision_state_dict: shape mismatch (is the state dict of another depth, or base_width != 64?): "
            + "; ".join(mismatched[:5])
            + (f"; and {len(mismatched) - 5} more" if len(mismatched) > 5 else "")
        )
    incompatible = model.load_state_dict(kept, strict=False)
    return LoadResult(sorted(incompatible.missing_keys), sorted(incompatible.unexpected_keys), skipped)
