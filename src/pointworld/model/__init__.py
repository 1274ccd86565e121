"""pointworld.model: the PointWorld world model in pure PyTorch.

serialization (z-order / Hilbert codes), sparse_conv (submanifold 3x3x3 conv on a voxel hash),
attention (serialized patch attention), ptv3 (Point Transformer V3 backbone), pointworld (the
predictor: PointWorldModel), encoders + efficientnet_lite (frozen 2D scene features), inference
(WorldModel and checkpoints), commands (`pointworld model info`). baselines belongs to training.
"""
