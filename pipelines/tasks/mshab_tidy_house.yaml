# MS-HAB TidyHouse: pick and place per target object, 1000 trajectories each, pooled over the
# 9 objects into Pick All / Place All (the paper's appendix A.1). Schema: schemas/task.schema.json.
# Settings shared by all MS-HAB tasks are in mshab_base.yaml.
#
# The 9 targets are MS-HAB's per-object RL checkpoints for this task
# (POLICY_TYPE_TASK_SUBTASK_TO_TARG_IDS['rl'] in mshab/evaluate.py; the `all` checkpoint, one
# policy for every object, is not used). With the assets installed,
# geohat_data.sim.tasks.installed_mshab_targets() lists the task_plans on disk.
family: mshab_tidy_house
inherit: mshab_base
description: "MS-HAB TidyHouse: pick / place each of 9 YCB objects; Pick All and Place All pools."

defaults:
  mshab: {task: tidy_house}

tasks:
  - {name: tidy_house_pick_002_master_chef_can, subtask: pick, target: 002_master_chef_can}
  - {name: tidy_house_pick_003_cracker_box, subtask: pick, target: 003_cracker_box}
  - {name: tidy_house_pick_004_sugar_box, subtask: pick, target: 004_sugar_box}
  - {name: tidy_house_pick_005_tomato_soup_can, subtask: pick, target: 005_tomato_soup_can}
  - {name: tidy_house_pick_007_tuna_fish_can, subtask: pick, target: 007_tuna_fish_can}
  - {name: tidy_house_pick_008_pudding_box, subtask: pick, target: 008_pudding_box}
  - {name: tidy_house_pick_009_gelatin_box, subtask: pick, target: 009_gelatin_box}
  - {name: tidy_house_pick_010_potted_meat_can, subtask: pick, target: 010_potted_meat_can}
  - {name: tidy_house_pick_024_bowl, subtask: pick, target: 024_bowl}
  - {name: tidy_house_place_002_master_chef_can, subtask: place, target: 002_master_chef_can}
  - {name: tidy_house_place_003_cracker_box, subtask: place, target: 003_cracker_box}
  - {name: tidy_house_place_004_sugar_box, subtask: place, target: 004_sugar_box}
  - {name: tidy_house_place_005_tomato_soup_can, subtask: place, target: 005_tomato_soup_can}
  - {name: tidy_house_place_007_tuna_fish_can, subtask: place, target: 007_tuna_fish_can}
  - {name: tidy_house_place_008_pudding_box, subtask: place, target: 008_pudding_box}
  - {name: tidy_house_place_009_gelatin_box, subtask: place, target: 009_gelatin_box}
  - {name: tidy_house_place_010_potted_meat_can, subtask: place, target: 010_potted_meat_can}
  - {name: tidy_house_place_024_bowl, subtask: place, target: 024_bowl}

pools:
  - name: tidy_house_pick_all
    description: "TidyHouse Pick All: one policy trained on the 9 objects' data."
    pool:
      - tidy_house_pick_002_master_chef_can
      - tidy_house_pick_003_cracker_box
      - tidy_house_pick_004_sugar_box
      - tidy_house_pick_005_tomato_soup_can
      - tidy_house_pick_007_tuna_fish_can
      - tidy_house_pick_008_pudding_box
      - tidy_house_pick_009_gelatin_box
      - tidy_house_pick_010_potted_meat_can
      - tidy_house_pick_024_bowl
  - name: tidy_house_place_all
    description: "TidyHouse Place All: one policy trained on the 9 objects' data."
    pool:
      - tidy_house_place_002_master_chef_can
      - tidy_house_place_003_cracker_box
      - tidy_house_place_004_sugar_box
      - tidy_house_place_005_tomato_soup_can
      - tidy_house_place_007_tuna_fish_can
      - tidy_house_place_008_pudding_box
      - tidy_house_place_009_gelatin_box
      - tidy_house_place_010_potted_meat_can
      - tidy_house_place_024_bowl
