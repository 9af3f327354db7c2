"""Stage 1, depth correction: the occupancy network Θ_occ (paper §3.3, M_out = Θ_occ(M_in)).

The pseudo point cloud from depth is voxelized into M_in, a 256 x 256 x 32 binary grid
(0.2 m voxels). Θ_occ predicts M_out, the occupancy of the 128 x 128 x 16 query grid
(0.4 m voxels): lower resolution is more forgiving of depth errors and matches the voxel
queries of stage 2. Θ_occ follows LMSCNet (Roldão et al., 2020), as the paper says:
"a lightweight UNet-like model ... mainly using 2D convolutions".

The trick of LMSCNet is to read the grid as a bird's-eye-view image whose channels are
the heights: M_in (B, X, Y, Z) becomes a (B, Z, X, Y) image, so cheap 2D convolutions do
most of the work. The layout (paper configuration)::

    M_in (B, 256, 256, 32) -> image (B, 32, 256, 256)
    encoder  1:1  32 ch 256²  -pool-> 1:2  48 ch 128²  -pool-> 1:4  64 ch 64²  -pool-> 1:8  80 ch 32²
    decoder  1:8 -> 4 ch -up-> 1:4 [+ encoder 1:4] -> 64 -> 8 ch
                     -up-> 1:2 [+ encoder 1:2, + 1:8 upsampled 4x] -> 48 -> 16 ch = 1 feature x 16 heights
    3D head  (B, 1, 128, 128, 16) -> 3D conv -> dilated 3D conv branches (dilation 1, 2, 3) -> 2 logits
    logits   (B, 2, 128, 128, 16): channel 0 empty, channel 1 occupied

About 0.31 M parameters (313,934; the release's network has 317,594, of which 2,060 sit
in two upsamplings to 1:1 that it builds but never uses at 1:2). The 2x upsamplings here are
4x4 transposed convolutions with stride 2 and padding 1; LMSCNet uses 6x6 kernels with
padding 2, which give the same output size with more weights. Trained with
`losses.occupancy_bce_loss`; `predict_occupancy` turns the logits into M_out for
`queries.propose`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from voxformer_edu import losses
from voxformer_edu.kitti import N_CLASSES
from voxformer_edu.protocol import PipelineModel, SemanticModel

__all__ = [
    "OccupancyConfig", "DoubleConv2d", "Encoder2d", "Decoder2d", "DilatedBranch3d", "OccupancyHead3d",
    "OccupancyNet", "LMSCNetConfig", "LMSCNet", "predict_occupancy",
]


@dataclass
class OccupancyConfig:
    input_shape: tuple[int, int, int] = (256, 256, 32)  # (X, Y, Z) of M_in; X, Y divisible by 8; Z = image channels
    output_shape: tuple[int, int, int] = (128, 128, 16)  # (X, Y, Z) of M_out; X, Y = half the input's
    encoder_channels: tuple[int, int, int, int] = (32, 48, 64, 80)  # 2D channels at 1:1, 1:2, 1:4, 1:8
    decoder_channels: tuple[int, int] = (4, 8)  # 2D channels sent up from 1:8 and from 1:4
    head_features: int = 1  # features per height entering the 3D head (1:2 channels = this x output Z)
    head_channels: int = 8  # channels of the 3D head's convolutions
    head_dilations: tuple[int, ...] = (1, 2, 3)  # one residual branch of two dilated 3x3x3 convs per entry
    classes: int = 2  # logits per voxel: 2 (empty, occupied)

    def check(self) -> None:
        """Consistency checks that would otherwise fail deep inside the forward pass."""
        X, Y, _ = self.input_shape
        x, y, _ = self.output_shape
        if X % 8 or Y % 8:
            raise ValueError(f"OccupancyConfig: input X, Y must be divisible by 8 (three 2x pools), got {self.input_shape}")
        if (x, y) != (X // 2, Y // 2):
            raise ValueError(f"OccupancyConfig: output X, Y must be half the input's ({X // 2}, {Y // 2}), "
                             f"got {self.output_shape}")

    @classmethod
    def paper(cls) -> "OccupancyConfig":
        """The released stage-1 network (LMSCNet at 1:2, about 0.31 M parameters)."""
        return cls()

    @classmethod
    def tiny(cls) -> "OccupancyConfig":
        """Few channels, same grids: runs on the real 256 x 256 x 32 data in class on a CPU."""
        return cls(encoder_channels=(8, 12, 16, 20), decoder_channels=(2, 4), head_channels=4, head_dilations=(1, 2))


class DoubleConv2d(nn.Sequential):
    """Two 3x3 convolutions with ReLU, optionally after a 2x2 max-pool (one encoder stage)."""

    def __init__(self, in_channels: int, out_channels: int, pool: bool):
        layers = [nn.MaxPool2d(2)] if pool else []
        layers += [
            nn.Conv2d(in_channels, out_channels, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_channels, out_channels, 3, padding=1),
            nn.ReLU(inplace=True),
        ]
        super().__init__(*layers)


class Encoder2d(nn.Module):
    """Four 2D stages over the bird's-eye image: 1:1, 1:2, 1:4, 1:8 of the input grid."""

    def __init__(self, in_channels: int, channels: tuple[int, int, int, int]):
        super().__init__()
        widths = (in_channels,) + tuple(channels)
        self.stages = nn.ModuleList(DoubleConv2d(widths[i], widths[i + 1], pool=i > 0) for i in range(4))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """(B, Z, X, Y) -> features at 1:1, 1:2, 1:4, 1:8, each (B, C_s, X/s, Y/s)."""
        features = []
        x = image
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features


class Decoder2d(nn.Module):
    """LMSCNet's decoder from 1:8 back to 1:2, with skip connections from the encoder."""

    def __init__(self, encoder_channels: tuple[int, int, int, int], decoder_channels: tuple[int, int],
                 out_channels: int):
        super().__init__()
        _, c2, c4, c8 = encoder_channels
        d8, d4 = decoder_channels
        self.squeeze_1_8 = nn.Conv2d(c8, d8, 3, padding=1)
        self.up_1_8 = nn.ConvTranspose2d(d8, d8, 4, stride=2, padding=1)  # 1:8 -> 1:4
        self.fuse_1_4 = nn.Conv2d(d8 + c4, c4, 3, padding=1)
        self.squeeze_1_4 = nn.Conv2d(c4, d4, 3, padding=1)
        self.up_1_4 = nn.ConvTranspose2d(d4, d4, 4, stride=2, padding=1)  # 1:4 -> 1:2
        self.up_1_8_to_1_2 = nn.ConvTranspose2d(d8, d8, 4, stride=4)  # 1:8 -> 1:2 directly
        self.fuse_1_2 = nn.Conv2d(d4 + c2 + d8, c2, 3, padding=1)
        self.squeeze_1_2 = nn.Conv2d(c2, out_channels, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        """Encoder features at 1:1..1:8 -> (B, out_channels, X/2, Y/2)."""
        _, f2, f4, f8 = features
        # 1. 1:8: squeeze the deepest features to a few channels.
        s8 = self.squeeze_1_8(f8)  # (B, d8, X/8, Y/8)
        # 2. 1:4: upsample, concatenate the encoder's 1:4 features, fuse and squeeze.
        x = torch.cat([self.up_1_8(s8), f4], dim=1)  # (B, d8 + c4, X/4, Y/4)
        s4 = self.squeeze_1_4(self.relu(self.fuse_1_4(x)))  # (B, d4, X/4, Y/4)
        # 3. 1:2: upsample, concatenate the encoder's 1:2 features and the 1:8 ones, fuse, squeeze.
        x = torch.cat([self.up_1_4(s4), f2, self.up_1_8_to_1_2(s8)], dim=1)  # (B, d4 + c2 + d8, X/2, Y/2)
        return self.squeeze_1_2(self.relu(self.fuse_1_2(x)))  # (B, out_channels, X/2, Y/2)


class DilatedBranch3d(nn.Sequential):
    """Two dilated 3x3x3 convolutions with batch norm (one branch of the head's ASPP block)."""

    def __init__(self, channels: int, dilation: int):
        super().__init__(
            nn.Conv3d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm3d(channels),
            nn.ReLU(inplace=True),
            nn.Conv3d(channels, channels, 3, padding=dilation, dilation=dilation, bias=False),
            nn.BatchNorm3d(channels),
        )


class OccupancyHead3d(nn.Module):
    """LMSCNet's segmentation head: 3D conv, parallel dilated residual branches, 3D conv to logits."""

    def __init__(self, in_features: int, channels: int, dilations: tuple[int, ...], n_logits: int = 2):
        super().__init__()
        self.lift = nn.Conv3d(in_features, channels, 3, padding=1)
        self.branches = nn.ModuleList(DilatedBranch3d(channels, d) for d in dilations)
        self.classify = nn.Conv3d(channels, n_logits, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """(B, F, X, Y, Z) -> (B, n_logits, X, Y, Z)."""
        # 1. Lift the few features per voxel to `channels`.
        x = self.relu(self.lift(volume))  # (B, channels, X, Y, Z)
        # 2. Sum of the dilated branches (growing receptive field), added back to x.
        x = self.relu(x + sum(branch(x) for branch in self.branches))  # (B, channels, X, Y, Z)
        # 3. Two logits per voxel.
        return self.classify(x)  # (B, n_logits, X, Y, Z)


class OccupancyNet(PipelineModel):
    """Θ_occ: M_in (B, X, Y, Z) at 0.2 m -> occupancy logits (B, 2, X/2, Y/2, Z') at 0.4 m."""

    kind = "occupancy"
    reads = ("m_in",)
    scored_against = "target_1_2"

    def __init__(self, config: OccupancyConfig):
        super().__init__()
        config.check()
        Z, z = config.input_shape[2], config.output_shape[2]
        self.config = config
        self.encoder = Encoder2d(Z, config.encoder_channels)
        self.decoder = Decoder2d(config.encoder_channels, config.decoder_channels, config.head_features * z)
        self.head = OccupancyHead3d(config.head_features, config.head_channels, config.head_dilations, config.classes)
        self.apply(self._init_weights)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        """He-normal convolutions (ReLU networks), zero biases; batch norm starts as identity."""
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d, nn.Conv3d)):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.BatchNorm3d):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def forward(self, m_in: torch.Tensor) -> torch.Tensor:
        """Predict the occupancy logits of the query grid.

        Args:
            m_in: Tensor of shape (B, X, Y, Z) = (B, 256, 256, 32) giving M_in, 1 (or True)
                where a voxel of the 0.2 m grid holds a pseudo-LiDAR point, else 0; bool or
                any numeric dtype, indexed [x, y, z] in the LiDAR frame.

        Returns:
            Tensor of shape (B, C, x, y, z) = (B, 2, 128, 128, 16) giving the logits of
            empty (channel 0) and occupied (channel 1) for every voxel of the 0.4 m grid;
            for `LMSCNet`, C = 20 class logits (train ids 0..19).
        """
        if m_in.ndim != 4 or tuple(m_in.shape[1:]) != tuple(self.config.input_shape):
            raise ValueError(
                f"OccupancyNet: m_in has shape {tuple(m_in.shape)}, "
                f"expected (B, {', '.join(map(str, self.config.input_shape))})"
            )
        B, X, Y, Z = m_in.shape
        x, y, z = self.config.output_shape
        n_feat = self.config.head_features
        dtype = next(self.parameters()).dtype
        # 1. The grid as a bird's-eye image: heights become channels.
        image = m_in.to(dtype).permute(0, 3, 1, 2)  # (B, Z, X, Y)
        # 2. 2D encoder over 1:1, 1:2, 1:4, 1:8.
        features = self.encoder(image)
        # 3. 2D decoder back to 1:2 with skip connections.
        bev = self.decoder(features)  # (B, F * z, x, y)
        # 4. Channels -> (features, heights): a 3D volume on the query grid.
        volume = bev.view(B, n_feat, z, x, y).permute(0, 1, 3, 4, 2)  # (B, F, x, y, z)
        # 5. 3D head: two (or `classes`) logits per voxel.
        return self.head(volume)  # (B, C, x, y, z)


    def inputs_of(self, batch: dict) -> tuple[torch.Tensor]:
        """(M_in,): the batch's "m_in" (B, 256, 256, 32) on the model's device."""
        return (torch.as_tensor(batch["m_in"]).to(self.device, non_blocking=True),)

    def loss(self, logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor | None = None,
             pos_weight: float | None = None) -> dict[str, torch.Tensor]:
        """{"loss": `losses.occupancy_bce_loss`} against the 1:2 train ids (occupied = not 0, not 255)."""
        if class_weights is not None:
            raise ValueError("occupancy: the BCE of occupancy takes pos_weight, not class weights")
        return {"loss": losses.occupancy_bce_loss(logits, target, pos_weight=pos_weight)}

    @torch.no_grad()
    def predict_batch(self, batch: dict) -> torch.Tensor:
        """M_out of a batch: bool Tensor (B, 128, 128, 16) on the model's device (`predict_occupancy`)."""
        return predict_occupancy(self.logits_of(batch))


@dataclass
class LMSCNetConfig(OccupancyConfig):
    """Θ_occ's shape with a 20-class head: the LMSCNet* baseline."""

    classes: int = N_CLASSES  # logits per voxel: empty + 19 semantic classes


class LMSCNet(SemanticModel, OccupancyNet):
    """The paper's LMSCNet* baseline (LMSCNet on pseudo-LiDAR from depth, Table 1), here at
    1:2: Θ_occ with 20 class logits per voxel, predicting SSC from M_in alone (no image
    features), trained and scored like stage 2."""

    kind = "lmscnet"

    def __init__(self, config: LMSCNetConfig):
        if config.classes != N_CLASSES:
            raise ValueError(f"LMSCNetConfig: classes must be {N_CLASSES} (empty + 19 classes), got {config.classes}")
        super().__init__(config)


def predict_occupancy(logits: torch.Tensor) -> torch.Tensor:
    """M_out from the occupancy logits: occupied where logit 1 > logit 0 (p_occ > 0.5).

    Args:
        logits: Tensor of shape (B, 2, X, Y, Z) giving the empty / occupied logits of
            `OccupancyNet`.

    Returns:
        bool Tensor of shape (B, X, Y, Z): M_out, the voxels to propose as queries (a tie
        counts as empty, like argmax).
    """
    if logits.ndim != 5 or logits.shape[1] != 2:
        raise ValueError(f"predict_occupancy: logits must have shape (B, 2, X, Y, Z), got {tuple(logits.shape)}")
    return logits[:, 1] > logits[:, 0]
