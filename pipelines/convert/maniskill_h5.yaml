# Conversion of ManiSkill RecordEpisode / MS-HAB h5 recordings (schema: h5_convert).
# Every key can be overridden per run (keyword arguments of convert_h5, flags of the CLI).

# Recorded camera uid -> dataset camera name. Fetch's own cameras in ManiSkill and MS-HAB.
cameras:
  fetch_head: head
  fetch_hand: wrist

# Proprio terms, in this order: qpos and qvel without Fetch's three virtual base joints, then the
# TCP (gripper_link) pose in the base frame (xyz + wxyz quaternion): 12 + 12 + 7 = 31 dims.
state_terms: [qpos, qvel, tcp_pose_wrt_base]

# obs/extra/<term> appended to the state (place tasks: obj_pose_wrt_base, goal_pos_wrt_base,
# is_grasped); named <term>_<i> in the dataset.
privileged_extras: []

# The paper's cut: keep steps 0..k where k is the first step whose success flag is set.
truncate_at_success: true
# Keep episodes that never succeed (e.g. random-action demos); skipped and counted otherwise.
keep_failed: false

# Clip recorded actions to the embodiment's bounds ([-1, 1]): PPO experts' raw means can leave
# the box, and the env only ever executed the clipped value.
clip_actions: true
# MS-HAB zeroes the head actions (head_pan, head_tilt) of its datasets; off keeps them as recorded.
zero_head_actions: false
head_action_dims: [8, 9]

# Images are stored as recorded; any other size is an error (no resizing here).
image_size: [128, 128]

embodiment: fetch_mshab
