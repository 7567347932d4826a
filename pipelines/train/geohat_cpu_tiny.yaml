# A small GeoHAT for CPU: tests, smoke runs and the end-to-end CPU measure. Same architecture and
# switches as geohat_paper.yaml, every size shrunk. The tiny ViT has no pretrained weights, so it
# trains in full (freeze: false) instead of frozen random features plus LoRA.
description: GeoHAT, tiny sizes for CPU
model:
  hidden_dim: 64
  vision:
    backbone: dinov2
    embed_dim: 64
    depth: 2
    num_heads: 2
    mlp_ratio: 4.0
    patch_size: 14
    pretrain_grid: 9           # 126 px / 14: no interpolation needed
    layerscale_init: 1.0
    weights: null
    freeze: false
    lora: {rank: 0}
  geometry:
    input: pointmap
    num_bands: 4
    hidden_dims: [64]
  fusion: gated
  camera_embedding: true
  decoder:
    num_blocks: 2
    num_heads: 4
    mlp_ratio: 4.0
    top_k: 64
    action_representation: hybrid
    state_hidden_dim: 128
    timestep_freq_dim: 64
    dropout: 0.0
  diffusion:
    num_train_timesteps: 100
    num_inference_steps: 10
    beta_schedule: squaredcos_cap_v2
    prediction_type: sample
    clip_sample: true
  loss: {arm_weight: 1.0, base_weight: 1.0}
training:
  seed: 0
  batch_size: 64
  max_steps: 30000             # the training command's --max-steps fits it to the time at hand
  optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 1.0e-6}
  lr_scheduler: {name: cosine, warmup_steps: 500}
  ema: {enabled: true, power: 0.75}
  precision: "32"
  horizon: 16
  n_action_steps: 8
  crop_size: 126
  random_crop: true
  cameras: [head, wrist]
  val_fraction: 0.1
  val_every_steps: 500
  checkpoint_every_steps: 500
  log_every_steps: 50
  num_workers: 1
