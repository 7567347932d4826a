# geohat_cpu_tiny at ~2x its training samples/s on CPU (bench/profile_train_step.py: 2.0-2.3x
# on one core; a 2-process run: 297 samples/s against 154-164; docs/learning_experiments.md
# section 25): 21 px patches (126 px / 21 = 6 x 6 = 36 tokens per view instead of 81, the same
# field of view), one ViT block, a decoder MLP of 2 x d, and Top-K 32 of the 72 visual tokens
# (tiny keeps 64 of 162: about the same share). Every GeoHAT component stays on: PointMap
# Fourier tokens, gated fusion, Top-K cross-attention, the hybrid whole-body decoder.
base: geohat_cpu_tiny
description: GeoHAT, tiny sizes for CPU, fewer and cheaper tokens per step
model:
  vision:
    depth: 1
    patch_size: 21
    pretrain_grid: 6           # 126 px / 21: no interpolation needed
  decoder:
    mlp_ratio: 2.0
    top_k: 32
