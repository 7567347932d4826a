# MS-HAB defaults shared by the three MS-HAB families (`inherit: mshab_base`): what every MS-HAB
# subtask env, expert and filter has in common. Schema: schemas/task.schema.json ($defs/file).
#
# A family file that says `inherit: <family>` starts from that family's `defaults` and
# `subtask_defaults`; each entry of `tasks` is then `defaults`, then
# `subtask_defaults[<its subtask>]`, then the entry itself, merged key by key (mappings merge,
# everything else is replaced).
#
# Facts from MS-HAB (github arth-shukla/mshab, main at commit 07602db; tests/test_mshab_vendor.py
# checks them against that source): mshab/utils/gen/gen_data.py (the generator: 252 GPU envs,
# 200 steps, env kwargs, accepted event labels, 1000 trajectories, seed 2024), mshab/envs/make.py
# (EnvConfig defaults, gym.make arguments, wrapper stack), mshab/evaluate.py (per-object
# checkpoint layout rl/{task}/{subtask}/{target}/{policy.pt,config.yml}). MS-HAB itself looks for
# checkpoints in $MS_ASSET_DIR/data/mshab_checkpoints, then ./mshab_checkpoints.
family: mshab_base
description: "Shared MS-HAB settings (no tasks of its own)."

defaults:
  kind: mshab
  env_module: mshab.envs
  env_kwargs:
    robot_uids: fetch
    control_mode: pd_joint_delta_pos
    # RGB + depth of fetch_head and fetch_hand for the recorder; the experts see depth only.
    obs_mode: rgbd
    sim_backend: gpu
    reward_mode: normalized_dense
    # EnvConfig defaults of mshab/envs/make.py (gen_data.py keeps them).
    render_mode: all
    shader_dir: minimal
    # gen_data.py's env_kwargs, exactly. There is no camera-size argument: MS-HAB main's envs
    # pass every unknown key on to ManiSkill's BaseEnv.__init__, which rejects it (a `cam_dim`
    # exists only on a side branch of MS-HAB); Fetch's cameras are 128x128 already, the size of
    # the paper's and the released datasets' images. With one env per process the collector adds
    # randomize_build_configs_per_env (see geohat_data/sim/mshab_env.py).
    require_build_configs_repeated_equally_across_envs: false
    add_event_tracker_info: true
    robot_force_mult: 0.001
    robot_force_penalty_min: 0.2
    target_randomization: false
  mshab:
    # task (set_table | tidy_house | prepare_groceries) is set by each family.
    split: train
    task_plan: "{asset_dir}/scene_datasets/replica_cad_dataset/rearrange/task_plans/{task}/{subtask}/{split}/{target}.json"
    spawn_data: "{asset_dir}/scene_datasets/replica_cad_dataset/rearrange/spawn_data/{task}/{subtask}/{split}/spawn_data.pt"
    wrappers:
      frame_stack: 3          # experts read 3 stacked depth frames of both cameras
      cat_state: true         # ... and the 42-dim state (qpos, qvel, tcp, obj, goal, is_grasped)
      cat_pixels: false
      stationary_base: false
      stationary_torso: false
      stationary_head: true   # FetchActionWrapper keeps the head still
      continuous_task: true   # ignore_terminations: full max_steps episodes
  trajectories: 1000
  # MS-HAB's episodes always run all 200 steps (its label filter judges whole episodes, and its
  # envs restore articulation state only on full resets); the cut at the first success is made
  # afterwards, when truncate_at_success is true.
  max_steps: 200
  truncate_at_success: true
  seed: 2024
  state:
    # 12 + 12 + 7 = 31 dims, the paper's non-privileged proprio.
    terms: [qpos, qvel, tcp_pose_wrt_base]
    privileged_extras: []
  # gpu: the most envs in one GPU batch (MS-HAB's 252 = 4 x 63 train scenes); the collector
  # uses the largest multiple of the task plan's scene count up to it. cpu: one env per process.
  num_envs: {gpu: 252, cpu: 2}
  cameras: {fetch_head: head, fetch_hand: wrist}
  zero_head_actions: true
  embodiment: fetch_mshab

subtask_defaults:
  pick:
    env_id: PickSubtaskTrain-v0
    expert: &sac
      type: mshab_sac
      checkpoint: "{checkpoint_root}/rl/{task}/{subtask}/{target}/policy.pt"
      config: "{checkpoint_root}/rl/{task}/{subtask}/{target}/config.yml"
    episode_filter: {type: mshab_label, accept: [straightforward_success]}
  place:
    env_id: PlaceSubtaskTrain-v0
    expert: *sac
    episode_filter: {type: mshab_label, accept: [placed_in_goal_success]}
    state:
      # The goal is an invisible virtual point: the paper adds "the target object pose and the
      # base target pose" (MS-HAB's obj_pose_wrt_base 7 + goal_pos_wrt_base 3): 31 + 10 = 41 dims.
      # is_grasped is left out: the paper excludes grasp-success signals.
      privileged_extras: [obj_pose_wrt_base, goal_pos_wrt_base]
  open:
    env_id: OpenSubtaskTrain-v0
    expert: &ppo
      type: mshab_ppo
      checkpoint: "{checkpoint_root}/rl/{task}/{subtask}/{target}/policy.pt"
      config: "{checkpoint_root}/rl/{task}/{subtask}/{target}/config.yml"
    episode_filter: {type: mshab_label, accept: [open_success]}
  close:
    env_id: CloseSubtaskTrain-v0
    expert: *ppo
    # gen_data.py's SUBTASK_TO_EPISODE_LABELS: kitchen_counter [closed_success]; the fridge
    # entry (close_fridge) also accepts success_then_excessive_collisions.
    episode_filter: {type: mshab_label, accept: [closed_success]}

