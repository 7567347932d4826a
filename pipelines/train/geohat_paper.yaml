# GeoHAT as the paper trains it (section 3 and appendix B): DINOv2 ViT-B/14 + LoRA r=16, d=512,
# Fourier encoder with B=4 bands, gated fusion, 24 decoder blocks with Top-64 cross-attention,
# sample prediction with a squared-cosine schedule of 100 steps, DDIM 10 steps at inference.
# Full training is GPU work (bf16); the backbone weights come from a local file:
#   model.vision.weights: /path/to/dinov2_vitb14_pretrain.pth   (or a .safetensors export)
# Without them the backbone starts from random init and the policy logs a warning.
description: GeoHAT, the paper's configuration (GPU)
model:
  hidden_dim: 512
  vision:
    backbone: dinov2
    embed_dim: 768
    depth: 12
    num_heads: 12
    mlp_ratio: 4.0
    patch_size: 14
    pretrain_grid: 37          # 518 px / 14: pos_embed is (1, 1 + 37 * 37, 768)
    layerscale_init: 1.0
    weights: null
    freeze: true
    lora: {rank: 16, alpha: 16.0, dropout: 0.1, targets: [qkv, proj]}
  geometry:
    input: pointmap            # ablation: none (RGB only)
    num_bands: 4
    hidden_dims: [768, 1024]   # [p; psi(p); v] (28) -> 768 -> 1024 -> 512: ~1.34M params
  fusion: gated                # ablations: addition, concatenation
  camera_embedding: true
  decoder:
    num_blocks: 24
    num_heads: 8
    mlp_ratio: 4.0
    top_k: 64                  # ablation: null (full attention), 32
    action_representation: hybrid   # ablations: single_stream, ordered_stream
    state_hidden_dim: 2048
    timestep_freq_dim: 256
    dropout: 0.0
  diffusion:
    num_train_timesteps: 100
    num_inference_steps: 10
    beta_schedule: squaredcos_cap_v2
    prediction_type: sample
    clip_sample: true
    clip_sample_range: 1.0
  loss: {arm_weight: 1.0, base_weight: 1.0}
training:
  seed: 0
  batch_size: 64
  max_steps: 30000             # 100000 for the pooled TidyHouse / PrepareGroceries scenes
  optimizer: {name: adamw, lr: 1.0e-4, weight_decay: 1.0e-6, betas: [0.9, 0.999], eps: 1.0e-8}
  lr_scheduler: {name: cosine, warmup_steps: 500}
  ema: {enabled: true, power: 0.75, inv_gamma: 1.0, min_value: 0.0, max_value: 0.9999, update_after_step: 0}
  grad_clip_norm: null
  precision: auto              # bf16-mixed on GPU, 32 on CPU
  horizon: 16
  n_action_steps: 8
  crop_size: 126
  random_crop: true
  cameras: [head, wrist]
  val_fraction: 0.1
  val_every_steps: 1000
  checkpoint_every_steps: 1000
  log_every_steps: 50
  num_workers: 4
