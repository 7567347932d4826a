# On-disk layout of a geohat dataset: dtype, chunking, sharding and codecs per array.
# Chosen by measurement (README "Storage layout"; bench/bench_storage.py reprints the figures).
name: geohat_v1
# Per-camera arrays live under data/<camera>/<key>; {H}, {W} are the camera's image size.
camera_arrays:
  rgb:
    dtype: uint8
    step_shape: ["{H}", "{W}", 3]
    chunk_steps: 16
    shard_steps: null
    codec: image_planar_delta_u8
  pointmap:
    dtype: float32
    step_shape: ["{H}", "{W}", 3]
    chunk_steps: 16
    shard_steps: null
    codec: pointmap_int16_planar_delta
  pointmap_valid:
    dtype: bool
    step_shape: ["{H}", "{W}"]
    chunk_steps: 16
    shard_steps: null
    codec: mask
  intrinsic_cv:
    dtype: float32
    step_shape: [3, 3]
    chunk_steps: 4096
    shard_steps: null
    codec: lowdim
# Per-camera arrays a store holds only where its source knows them (format version 2): each
# camera's pose in the robot base frame, camera-to-base (p_base = R p_cam + t), OpenCV camera
# axes, per step. Written by `collect` and the h5 import; absent for bags without TF.
optional_camera_arrays:
  cam_pose_wrt_base:
    dtype: float32
    step_shape: [4, 4]
    chunk_steps: 4096
    shard_steps: null
    codec: lowdim
# Per-step vectors under data/<key>; {S}, {A} are the embodiment's state and action sizes.
step_arrays:
  state:
    dtype: float32
    step_shape: ["{S}"]
    chunk_steps: 4096
    shard_steps: null
    codec: lowdim
  action:
    dtype: float32
    step_shape: ["{A}"]
    chunk_steps: 4096
    shard_steps: null
    codec: lowdim
codecs:
  # Planar (C, H, W) order + byte delta along rows turns flat rendered regions into zero runs.
  image_planar_delta_u8:
    transpose_hwc_to_chw: true
    delta: uint8
    blosc: {cname: zstd, clevel: 3, shuffle: shuffle, typesize: 1}
  # Stored as int16 in steps of 2e-4 (scaled) = 1 mm of real distance, the depth resolution of
  # both the simulator (int16 mm) and the RealSense (16UC1 mm): z stays exact, x and y move by at
  # most 0.5 mm. Decoded to float32. Exact zeros stay zero, so "invalid <=> all-zero" survives.
  pointmap_int16_planar_delta:
    transpose_hwc_to_chw: true
    fixed_scale: {scale: 5000, astype: int16}
    delta: int16
    blosc: {cname: zstd, clevel: 4, shuffle: shuffle, typesize: 2}
  mask:
    blosc: {cname: zstd, clevel: 3, shuffle: bitshuffle, typesize: 1}
  lowdim:
    blosc: {cname: zstd, clevel: 3, shuffle: shuffle, typesize: 4}
