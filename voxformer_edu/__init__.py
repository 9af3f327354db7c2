"""voxformer_edu: a tutorial re-implementation of VoxFormer (Li et al., CVPR 2023).

Camera-based 3D semantic scene completion in two stages: depth -> pseudo point cloud ->
occupancy correction -> sparse voxel queries (stage 1); deformable cross-attention to the
images, mask tokens, 3D deformable self-attention, per-voxel classes (stage 2).
"""

__version__ = "0.1.0"
