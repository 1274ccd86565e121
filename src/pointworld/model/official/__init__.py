"""The released NVlabs PointWorld architecture, ported to pure PyTorch so its checkpoints run on a CPU.

- config.py: OfficialConfig (the released sizes and the checkpoint contract it came from);
- dinov3.py: the frozen DINOv3 ViT (RoPE, storage tokens, LayerScale, masked k-bias) and its layer taps;
- image_features.py: projecting scene points into the views and sampling the ViT patch tokens;
- ptv3.py: the official PTv3 serialization (batch-min grid origin, per-level depth, input-order ties);
- features.py: the official per-point scene (31) and robot (16) input features;
- model.py: OfficialPointWorld (feature encoders, robot MLP + embeddings, backbone, FiLM heads);
- convert.py: reading an official `torch.save` checkpoint safely and writing a pointworld checkpoint.
"""
