"""Stage 2, VoxFormer-S and VoxFormer-T: images and query proposals to per-voxel classes
(paper §3.2 "Overall Architecture", §3.4 "Stage-2: Class-Specific Segmentation", Fig. 2).

`VoxFormer.forward` follows Fig. 2 from left to right, with the paper's sizes::

    images    (B, T, 370, 1220, 3) uint8   T = 1 (VoxFormer-S) or 5 (VoxFormer-T)
    1. F^2D   (B, T, d, 24, 77)            ResNet-50 layer3 + FPN, stride 16 (`backbone`)
    2. Q_p    (B, Np, d)                   Eq. 2: rows of the query table Q where M_out is 1
    3. Q̂_p    (B, Np, d)                   Eq. 4: n_cross deformable cross-attention layers
    4. F^3D   (B, h·w·z, d)                Q̂_p at their voxels, the mask token m elsewhere
    5. F̂^3D   (B, h·w·z, d)                Eq. 5: n_self 3D deformable self-attention layers
    6.        (B, d, 256, 256, 32)         trilinear upsampling from h x w x z = 128 x 128 x 16
    7. logits (B, 20, 256, 256, 32)        LayerNorm over d, Linear d -> 20, per voxel

with B batch, T frames, d = 128, Np proposals per sample (padded to the largest of the
batch; `queries.Proposals` carries the mask). Each cross-attention layer projects the
proposals' voxel centres (the 3D reference points, in the current LiDAR frame) into
every frame with the full P2, Tr and the frame's relative pose, and averages over the
frames that see them (the hit views). The learned positional embedding is added to the
queries of every attention layer: to the proposals in step 3 and to all voxels, mask
tokens included, in step 5.

Stage 1's occupancy M_out (B, 128, 128, 16) picks the proposals. A preset whose query
grid is coarser than M_out (`VoxFormerConfig.tiny`, 64 x 64 x 8) max-pools M_out to it:
a query is proposed when any of its sub-voxels is occupied. `VoxFormerConfig.proposals`
swaps Eq. 2 for the dense or random baselines of the paper's Table 4, and a
`queries.Proposals` can be passed instead of M_out. With `n_cross = 0` or `n_self = 0`
(Table 8's ablations) the layers of that attention are left out, and without
cross-attention the images are not read at all.

Output and evaluation. The logits come out at `output_shape`: the benchmark grid
256 x 256 x 32 for the paper, 128 x 128 x 16 for `tiny` (trained against the 1:2 target
`target_1_2`). Scores are always computed on the benchmark grid: `VoxFormer.predict`
returns train ids at 256 x 256 x 32 whatever the preset, through `upsample_to_benchmark`
(nearest upsampling of the argmax; the same as the argmax of nearest-upsampled logits).
The trilinear upsampling uses align_corners=False, which keeps every voxel centre where
the grids put it (fine voxel i sits at coarse coordinate (i + 0.5) / 2 - 0.5); the release
uses align_corners=True, which stretches the coarse grid by up to half a coarse voxel
towards the edges of the volume.

Parameters (`parameter_table`), paper preset: what is built and used is 43,051,924, of
which the query table is 33,554,432 and the backbone (ResNet-50 to layer3) 8,543,296. The
paper's 57.90 M (Table 7) also counts ResNet-50's layer4, which the release builds but
never reads: 43,051,924 + 14,964,736 = 58,016,660, 0.20 % above 57.90 M.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from voxformer_edu import geometry, queries
from voxformer_edu.attention import CrossAttentionLayer, SelfAttentionLayer
from voxformer_edu.attention_core import check_core
from voxformer_edu.backbone import ImageBackbone, ImageBackboneConfig
from voxformer_edu.geometry import Camera
from voxformer_edu.grid import BENCHMARK_GRID, QUERY_GRID, VoxelGrid
from voxformer_edu.kitti import N_CLASSES
from voxformer_edu.protocol import SemanticModel, upsample_to_benchmark
from voxformer_edu.queries import Proposals, VoxelQueries

__all__ = [
    "OFFSETS_S", "OFFSETS_T", "VoxFormerConfig", "check_config", "VoxFormer", "OutputHead", "upsample_to_benchmark",
    "parameter_table", "RESNET50_LAYER4_PARAMETERS",
]

GRID_SHAPE = BENCHMARK_GRID.shape  # (256, 256, 32)
OFFSETS_S = (0,)  # VoxFormer-S: the current frame only
OFFSETS_T = (0, -12, -9, -6, -3)  # VoxFormer-T: current first, then 4 earlier frames (the release's offsets)
RESNET50_LAYER4_PARAMETERS = 14_964_736  # ResNet-50's layer4, counted in the paper's 57.90 M but never built here
TRUNK_NAMES = {"resnet": "ResNet to layer3", "efficientnet-lite0": "EfficientNet-Lite0 to stride 16"}  # parameter_table


@dataclass
class VoxFormerConfig:
    """Shape of stage 2; the defaults are the paper's VoxFormer-S (`paper`)."""

    backbone: ImageBackboneConfig = field(default_factory=ImageBackboneConfig.paper)  # F^2D; its out_channels must equal d
    query_grid: tuple[int, int, int] = QUERY_GRID.shape  # (h, w, z) voxel queries over the SSC volume, indexed [x, y, z]
    d: int = 128  # embedding dimension of queries, image features and voxel features
    n_cross: int = 3  # deformable cross-attention layers (Eq. 4)
    n_self: int = 2  # 3D deformable self-attention layers (Eq. 5)
    heads: int = 8  # attention heads M of every layer
    points: int = 8  # sampling points P per head (and per frame in cross-attention)
    ffn_dim: int = 256  # hidden width of every layer's feed-forward network
    dropout: float = 0.1  # dropout on attention updates and in the feed-forward networks
    frame_offsets: tuple[int, ...] = OFFSETS_S  # frames relative to the current one, current first (OFFSETS_S/_T)
    output_shape: tuple[int, int, int] = GRID_SHAPE  # (X, Y, Z) of the logits; divides the benchmark grid 256 x 256 x 32
    n_classes: int = N_CLASSES  # empty + 19 semantic classes
    proposals: str = "occupancy"  # which queries attend to the images: Eq. 2's "occupancy" of M_out, or Table 4's
    # "dense" (every voxel) and "random" (as many voxels as M_out proposes, drawn uniformly; seeded 0 in eval mode)
    attention_core: str = "fast"  # the implementation of Eq. 3 in every attention layer: "reference" (grid_sample,
    # readable), "fast" (embedding_bag) or "compiled" (a C++ CPU kernel, "fast" where it cannot be built);
    # equal up to float rounding (`attention_core`)

    @property
    def n_frames(self) -> int:
        """T, the number of images per sample."""
        return len(self.frame_offsets)

    def check(self) -> None:
        """`check_config`."""
        check_config(self)

    @property
    def queries(self) -> VoxelGrid:
        """The query grid: the SSC volume cut into `query_grid` voxels (0.4 m for the paper)."""
        return BENCHMARK_GRID.at_shape(self.query_grid)

    @classmethod
    def paper(cls, temporal: bool = False, pretrained: str | None = None) -> "VoxFormerConfig":
        """VoxFormer-S (current image only), or VoxFormer-T with `temporal` (the current image
        and 4 earlier ones at the release's offsets −12, −9, −6, −3).

        Args:
            temporal: VoxFormer-T instead of VoxFormer-S.
            pretrained: local path of torchvision ResNet-50 weights for the backbone, whose
                paper preset freezes the stem, layer1 and every BatchNorm (see
                `ImageBackboneConfig.paper`); None for a random initialisation.
        """
        return cls(backbone=ImageBackboneConfig.paper(pretrained), frame_offsets=OFFSETS_T if temporal else OFFSETS_S)

    @classmethod
    def tiny(cls, temporal: bool = False) -> "VoxFormerConfig":
        """A model that trains a step in about a second on a laptop CPU: ResNet-18 at a
        quarter width, d = 32, a 64 x 64 x 8 query grid of 0.8 m voxels, one layer of each
        attention, logits at 128 x 128 x 16 (train against `target_1_2`); the readable
        "reference" attention core, the one the notebooks explain."""
        return cls(
            backbone=ImageBackboneConfig.tiny(),
            query_grid=(64, 64, 8),
            d=32,
            n_cross=1,
            n_self=1,
            heads=4,
            points=4,
            ffn_dim=64,
            frame_offsets=OFFSETS_T if temporal else OFFSETS_S,
            output_shape=(128, 128, 16),
            attention_core="reference",
        )

    @classmethod
    def small(cls, temporal: bool = False) -> "VoxFormerConfig":
        """The paper's query grid on a CPU budget: `tiny`'s widths (ResNet-18 at a quarter
        width, d = 32, 4 heads of 4 points, one layer of each attention) on the paper's
        128 x 128 x 16 queries of 0.4 m, one per voxel of stage 1's M_out, so a pole or a
        person is not smaller than its query; logits at 128 x 128 x 16 (train against
        `target_1_2`), like LMSCNet*'s; the "fast" attention core."""
        return replace(cls.tiny(temporal), query_grid=QUERY_GRID.shape, attention_core="fast")

    @classmethod
    def lite0(cls, temporal: bool = False) -> "VoxFormerConfig":
        """`small` on ImageNet features: EfficientNet-Lite0's pretrained trunk to stride 16,
        frozen (`ImageBackboneConfig.lite0`, cached in training), and the paper's three
        cross-attention layers; one self-attention layer, d = 32 and 4 heads of 4 points as in
        `small`, what a 2-hour CPU run of 2,000 steps affords (docs/research.md, the step costs)."""
        return replace(cls.small(temporal), backbone=ImageBackboneConfig.lite0(out_channels=32), n_cross=3)

    @classmethod
    def lite0_finetune(cls, temporal: bool = False) -> "VoxFormerConfig":
        """`lite0` with the last stage of the trunk (blocks 8..10, 0.44 M parameters) trained,
        its BatchNorm frozen: blocks 0..7 stay frozen and cached, so a step costs about what
        `lite0`'s does (docs/research.md, the levers)."""
        return replace(cls.lite0(temporal), backbone=ImageBackboneConfig.lite0(out_channels=32, frozen_stages=4))


def check_config(config: VoxFormerConfig) -> None:
    """Consistency checks that would otherwise fail deep inside the forward pass."""
    if config.backbone.out_channels != config.d:
        raise ValueError(
            f"VoxFormerConfig: the backbone gives {config.backbone.out_channels} channels but d={config.d}; "
            "image features and queries must share d"
        )
    try:
        config.queries
    except ValueError as exc:
        raise ValueError(f"VoxFormerConfig.query_grid: {exc}") from None
    if any(g % n for g, n in zip(GRID_SHAPE, config.output_shape)):
        raise ValueError(f"VoxFormerConfig: output_shape {config.output_shape} must divide the benchmark grid {GRID_SHAPE}")
    if not config.frame_offsets or config.frame_offsets[0] != 0:
        raise ValueError(f"VoxFormerConfig: frame_offsets must start with 0 (the current frame), got {config.frame_offsets}")
    if config.proposals not in queries.STRATEGIES:
        raise ValueError(f"VoxFormerConfig: proposals must be one of {queries.STRATEGIES}, got {config.proposals!r}")
    check_core(config.attention_core, "VoxFormerConfig: attention_core")
    for name in ("n_cross", "n_self"):
        if not isinstance(getattr(config, name), int) or getattr(config, name) < 0:
            raise ValueError(f"VoxFormerConfig: {name} must be an int >= 0 (0: no such layer), got {getattr(config, name)!r}")


class OutputHead(nn.Module):
    """Output stage (§3.4): trilinear upsampling of the refined voxel features to the output
    grid, then LayerNorm over d and Linear d -> classes for every voxel."""

    def __init__(self, d: int, n_classes: int, output_shape: tuple[int, int, int]):
        super().__init__()
        self.output_shape = tuple(output_shape)
        self.norm = nn.LayerNorm(d)
        self.classifier = nn.Linear(d, n_classes)
        nn.init.ones_(self.norm.weight)
        nn.init.zeros_(self.norm.bias)
        nn.init.xavier_uniform_(self.classifier.weight)
        nn.init.zeros_(self.classifier.bias)

    def forward(self, voxels: Tensor, grid: tuple[int, int, int]) -> Tensor:
        """(B, h·w·z, d) voxel features, x-major -> logits (B, n_classes, X, Y, Z)."""
        B, N, d = voxels.shape
        h, w, z = grid
        x = voxels.transpose(1, 2).reshape(B, d, h, w, z)  # (B, d, h, w, z)
        # 1. Trilinear upsampling to the output grid.
        x = F.interpolate(x, size=self.output_shape, mode="trilinear", align_corners=False)  # (B, d, X, Y, Z)
        # 2. LayerNorm over d and a linear classifier, per voxel.
        x = self.classifier(self.norm(x.movedim(1, -1)))  # (B, X, Y, Z, n_classes)
        return x.movedim(-1, 1)  # (B, n_classes, X, Y, Z)


class VoxFormer(SemanticModel):
    """Stage 2 of VoxFormer (Fig. 2): VoxFormer-S with one frame, VoxFormer-T with several."""

    reads = ("images", "P2", "Tr", "lidar_to_frame", "m_out")

    def __init__(self, config: VoxFormerConfig):
        super().__init__()
        check_config(config)
        self.config = config
        c = config
        self.backbone = ImageBackbone(c.backbone)
        self.queries = VoxelQueries(c.query_grid, c.d)
        self.cross_layers = nn.ModuleList(
            CrossAttentionLayer(c.d, c.heads, c.points, c.ffn_dim, c.dropout, c.attention_core) for _ in range(c.n_cross)
        )
        self.self_layers = nn.ModuleList(
            SelfAttentionLayer(c.d, c.heads, c.points, c.ffn_dim, c.dropout, c.attention_core) for _ in range(c.n_self)
        )
        self.head = OutputHead(c.d, c.n_classes, c.output_shape)
        centres = c.queries.centres()  # (h, w, z, 3)
        self.register_buffer(
            "voxel_centres", torch.as_tensor(centres, dtype=torch.float32).reshape(-1, 3), persistent=False
        )  # (Nq, 3), metres, LiDAR frame, x-major like the query table

    @property
    def kind(self) -> str:
        """"voxformer-s" (the current frame only) or "voxformer-t" (`config.frame_offsets` with earlier frames)."""
        return "voxformer-s" if self.config.n_frames == 1 else "voxformer-t"

    def image_features(self, images: Tensor) -> Tensor:
        """F^2D of every frame.

        Args:
            images: uint8 Tensor of shape (B, T, H, W, 3) giving RGB images, current frame
                first (the dataset's "images").

        Returns:
            Tensor of shape (B, T, d, ceil(H / 16), ceil(W / 16)) giving the FPN features.
        """
        B, T, H, W, _ = images.shape
        x = self.backbone.encode(images)  # (B·T, d, Hf, Wf), cached when the trunk is frozen
        return x.view(B, T, *x.shape[1:])  # (B, T, d, Hf, Wf)

    def propose(self, m_out: Tensor | Proposals) -> Proposals:
        """Eq. 2's selection of query proposals on this model's query grid.

        Args:
            m_out: bool (or 0/1) Tensor of shape (B, X, Y, Z) giving stage 1's occupancy,
                indexed [x, y, z], on the query grid or on a finer grid whose sizes are
                multiples of it (then max-pooled: a query is proposed when any of its
                sub-voxels is occupied); or a `queries.Proposals` on the query grid, used
                as given (e.g. `queries.propose(m, "dense")` or `"random"`). From a
                Tensor, `config.proposals` chooses: Eq. 2's occupied voxels, every voxel
                ("dense"), or as many voxels as are occupied drawn at random ("random").

        Returns:
            `queries.Proposals` on the model's device.
        """
        h, w, z = self.config.query_grid
        device = self.voxel_centres.device
        if isinstance(m_out, Proposals):
            if m_out.index.ndim != 2 or m_out.mask.shape != m_out.index.shape:
                raise ValueError(
                    f"Proposals: index and mask must both be (B, Np), got {tuple(m_out.index.shape)}, {tuple(m_out.mask.shape)}"
                )
            if m_out.index.numel() and not 0 <= int(m_out.index.min()) <= int(m_out.index.max()) < h * w * z:
                raise ValueError(f"Proposals: indices must lie in 0..{h * w * z - 1} for the query grid {(h, w, z)}")
            return Proposals(m_out.index.to(device), m_out.mask.to(device), m_out.count.to(device))
        m_out = torch.as_tensor(m_out, device=device)
        if m_out.ndim != 4 or any(n < g or n % g for n, g in zip(m_out.shape[1:], (h, w, z))):
            raise ValueError(
                f"m_out must be (B, X, Y, Z) with X, Y, Z multiples of the query grid {(h, w, z)}, got {tuple(m_out.shape)}"
            )
        factor = tuple(n // g for n, g in zip(m_out.shape[1:], (h, w, z)))
        occupancy = geometry.downsample_occupancy(m_out, factor)  # (B, h, w, z)
        if self.config.proposals == "random":  # training draws from torch's stream; evaluation repeats itself
            generator = None if self.training else torch.Generator(device).manual_seed(0)
            return queries.random_like(occupancy, generator)
        return queries.propose(occupancy, self.config.proposals)

    def _prepare_inputs(self, images: Tensor, camera: Camera) -> tuple[Tensor, Camera]:
        """Shape checks; everything onto the model's device, the camera in its dtype."""
        dtype, device = self.voxel_centres.dtype, self.voxel_centres.device
        T = self.config.n_frames
        images = torch.as_tensor(images, device=device)
        if images.ndim != 5 or images.shape[1] != T or images.shape[-1] != 3 or images.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 (B, T={T}, H, W, 3), got {images.dtype} {tuple(images.shape)}")
        B, _, H, W, _ = images.shape
        if camera.P2.shape[0] != B or camera.n_frames != T or camera.image_hw != (H, W):
            raise ValueError(
                f"camera must hold B={B} samples of T={T} frames of {H} x {W} images, got {camera.P2.shape[0]} of "
                f"{camera.n_frames} of {camera.image_hw[0]} x {camera.image_hw[1]}"
            )
        return images, camera.to(device, dtype)

    def forward(self, images: Tensor, camera: Camera, m_out: Tensor | Proposals, trace: dict | None = None) -> Tensor:
        """Semantic scene completion logits from the images and stage 1's occupancy.

        Args:
            images: uint8 Tensor of shape (B, T, H, W, 3) giving RGB images of the T =
                len(config.frame_offsets) frames, current first.
            camera: `geometry.Camera` of the B samples' T frames (P2, Tr, the transforms
                from the current LiDAR frame to each frame's, the image size H x W).
            m_out: bool Tensor of shape (B, X, Y, Z) giving stage 1's occupancy on the
                query grid or a multiple of it (paper: (B, 128, 128, 16)), or a
                `queries.Proposals`; see `propose`. No proposal at all is fine: every voxel
                then starts as the mask token.
            trace: a dict to receive what the first cross-attention layer is given
                ("query", "query_pos", "centres", "mask", "features", "camera"), for
                `predict_with_attention`; None keeps nothing.

        Returns:
            Tensor of shape (B, n_classes, X, Y, Z) = (B, 20, *config.output_shape) giving
            unnormalised class scores per voxel of the output grid, indexed [x, y, z] in the
            current LiDAR frame.
        """
        images, camera = self._prepare_inputs(images, camera)
        B = images.shape[0]
        grid = self.config.query_grid

        # 1. Image features F^2D of every frame (none without cross-attention: Table 8's ablation).
        features = self.image_features(images) if self.cross_layers else None  # (B, T, d, Hf, Wf)

        # 2. Query proposals (Eq. 2): Q_p, their positional embeddings and voxel centres.
        proposals = self.propose(m_out)
        if proposals.index.shape[0] != B:
            raise ValueError(f"m_out holds {proposals.index.shape[0]} samples but images hold {B}")
        x, pos = self.queries(proposals)  # (B, Np, d), (B, Np, d)
        centres = self.voxel_centres[proposals.index]  # (B, Np, 3), metres, current LiDAR frame

        # 3. Deformable cross-attention from the proposals to their hit views (Eq. 4).
        if trace is not None:
            trace.update(query=x, query_pos=pos, centres=centres, mask=proposals.mask, features=features, camera=camera)
        for layer in self.cross_layers:
            x = layer(x, pos, centres, features, camera, proposals.mask)  # (B, Np, d)

        # 4. F^3D: the updated proposals at their voxels, the mask token everywhere else.
        voxels = self.queries.complete(x, proposals)  # (B, Nq, d)

        # 5. 3D deformable self-attention over all voxels (Eq. 5), positional embedding on every voxel.
        pos_all = self.queries.positional_embedding()[None]  # (1, Nq, d)
        for layer in self.self_layers:
            voxels = layer(voxels, pos_all, grid)  # (B, Nq, d)

        # 6-7. Upsample to the output grid, classify every voxel.
        return self.head(voxels, grid)  # (B, n_classes, X, Y, Z)

    @torch.no_grad()
    def predict_with_attention(self, images: Tensor, camera: Camera,
                               m_out: Tensor | Proposals) -> tuple[Tensor, dict[str, Tensor]]:
        """`predict`, and where its first cross-attention layer (Eq. 4) sampled the images,
        for figures and recordings: one forward pass that keeps the first layer's inputs
        (`forward`'s `trace`), handed to `DeformableCrossAttention.sampling`.

        Arguments as in `forward`; runs without gradients in the model's current mode.

        Returns:
            labels: as `predict`, int64 (B, 256, 256, 32);
            dict of
            "centres": (B, Np, 3) the proposals' voxel centres, metres, current LiDAR frame;
            "mask": bool (B, Np), True for real proposals (False: padding);
            "pixels": (B, T, Np, M, P, 2) the sampling points p + δp of every head as pixel
                coordinates (u, v) of each frame, in P2's convention (pixel i's centre at i);
            "weights": (B, T, Np, M, P) their attention weights (each head's P sum to 1);
            "hit": bool (B, T, Np), the views a proposal projects into.
        """
        if not self.cross_layers:
            raise ValueError("predict_with_attention: this model has no cross-attention layer (n_cross = 0)")
        # 1. The forward pass, keeping the first cross-attention's inputs.
        seen = {}
        labels = upsample_to_benchmark(self(images, camera, m_out, trace=seen).argmax(1))  # (B, 256, 256, 32)
        # 2. Its sampling locations, normalised -> pixels (`geometry.normalize_pixels` inverted).
        H, W = seen["camera"].image_hw
        feature_hw = tuple(seen["features"].shape[-2:])  # (Hf, Wf)
        locations, weights, hit = self.cross_layers[0].attn.sampling(seen["query"], seen["query_pos"], seen["centres"],
                                                                     feature_hw, seen["camera"], seen["mask"])
        pixels = locations * torch.tensor([W, H], dtype=locations.dtype, device=locations.device) - 0.5  # (B, T, Np, M, P, 2)
        return labels, {"centres": seen["centres"], "mask": seen["mask"], "pixels": pixels, "weights": weights, "hit": hit}

    @torch.no_grad()
    def predict(self, images: Tensor, camera: Camera, m_out: Tensor | Proposals) -> Tensor:
        """Train ids on the benchmark grid, whatever the output grid of the preset.

        Arguments as in `forward`. Runs without gradients in the model's current mode
        (call `.eval()` first for dropout off and BatchNorm's running statistics).

        Returns:
            int64 Tensor of shape (B, 256, 256, 32) giving the argmax class 0..19 of every
            voxel, nearest-upsampled (`upsample_to_benchmark`) when the output grid is
            coarser; indexed [x, y, z] in the current LiDAR frame.
        """
        return upsample_to_benchmark(self(images, camera, m_out).argmax(1))

    def inputs_of(self, batch: dict) -> tuple[Tensor, Camera, Tensor]:
        """(images, camera, m_out) of a collated batch of `data.Stage2Frames` items ("images",
        "m_out" and the camera's "P2", "Tr", "lidar_to_frame"), on the model's device."""
        return (batch["images"].to(self.device, non_blocking=True), Camera.from_batch(batch),
                batch["m_out"].to(self.device, non_blocking=True))

    def prepare_training(self) -> None:
        """The image trunk's frozen stages encode each image once per run, when they reach
        stride 16 (`backbone.FeatureCache`)."""
        if self.backbone.trunk.cacheable:
            self.backbone.cache_features()


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_table(model: VoxFormer) -> dict[str, int]:
    """Parameter count of every part of the model, frozen parameters included.

    Returns:
        dict from part name to count, in the order of Fig. 2, and "total", their sum (all
        of `model.parameters()`). Add `RESNET50_LAYER4_PARAMETERS` to compare the paper
        preset with the paper's 57.90 M, which counts ResNet-50's unused layer4.
    """
    q = model.queries
    table = {
        f"backbone ({TRUNK_NAMES[model.config.backbone.architecture]})": _count(model.backbone.trunk),
        "FPN": _count(model.backbone.fpn),
        "query table Q": q.table.numel(),
        "positional embedding + mask token": sum(p.numel() for p in (q.pos_x, q.pos_y, q.pos_z, q.mask_token)),
        "cross-attention layers": _count(model.cross_layers),
        "self-attention layers": _count(model.self_layers),
        "output head": _count(model.head),
    }
    table["total"] = sum(table.values())
    return table
