# Fetch as MS-HAB drives it: pd_joint_delta_pos, 13-dim normalized actions, 31-dim proprio.
# Order of qpos/qvel is ManiSkill's Fetch joint order with the three virtual base joints removed.
name: fetch_mshab
# ManiSkill's default control frequency (SimConfig.control_freq), which MS-HAB keeps; every
# collected episode also records its env's own control_freq_hz.
control_hz: 20
state:
  names: [
    qpos_torso_lift, qpos_head_pan, qpos_shoulder_pan, qpos_head_tilt, qpos_shoulder_lift,
    qpos_upperarm_roll, qpos_elbow_flex, qpos_forearm_roll, qpos_wrist_flex, qpos_wrist_roll,
    qpos_r_finger, qpos_l_finger,
    qvel_torso_lift, qvel_head_pan, qvel_shoulder_pan, qvel_head_tilt, qvel_shoulder_lift,
    qvel_upperarm_roll, qvel_elbow_flex, qvel_forearm_roll, qvel_wrist_flex, qvel_wrist_roll,
    qvel_r_finger, qvel_l_finger,
    tcp_x, tcp_y, tcp_z, tcp_qw, tcp_qx, tcp_qy, tcp_qz]
  units: "rad, m (prismatic), rad/s, m/s; TCP pose in the base frame (m, wxyz quaternion)"
action:
  # Each dimension: name, kind (delta: change of a joint target per step; velocity: a rate held for
  # the step; absolute: a target position) and the physical meaning of +-1.
  dims:
    - {name: shoulder_pan, kind: delta, scale: "0.1 rad"}
    - {name: shoulder_lift, kind: delta, scale: "0.1 rad"}
    - {name: upperarm_roll, kind: delta, scale: "0.1 rad"}
    - {name: elbow_flex, kind: delta, scale: "0.1 rad"}
    - {name: forearm_roll, kind: delta, scale: "0.1 rad"}
    - {name: wrist_flex, kind: delta, scale: "0.1 rad"}
    - {name: wrist_roll, kind: delta, scale: "0.1 rad"}
    - {name: gripper, kind: absolute, scale: "-1 closed .. +1 open"}
    - {name: head_pan, kind: delta, scale: "0.1 rad"}
    - {name: head_tilt, kind: delta, scale: "0.1 rad"}
    - {name: torso_lift, kind: delta, scale: "0.1 m"}
    - {name: base_forward, kind: velocity, scale: "1 m/s"}
    - {name: base_yaw, kind: velocity, scale: "3.14 rad/s"}
  bounds: [-1.0, 1.0]
  # The paper's decomposition: arm subspace = 7 joints + gripper + torso + 2 head (11), base = 2.
  subspaces:
    arm: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
    base: [11, 12]
