# MS-HAB SetTable subtasks: the paper's seven SetTable tasks, plus close_fridge. Schema: schemas/task.schema.json.
# Settings shared by all MS-HAB tasks are in mshab_base.yaml. Adding a task is adding an entry
# here, or a file under pipelines/tasks/ (or in a folder on $GEOHAT_TASKS_PATH): no code.
family: mshab_set_table
inherit: mshab_base
description: "MS-HAB SetTable: pick/place the apple and the bowl, open/close the fridge and the drawer."

defaults:
  mshab: {task: set_table}

tasks:
  - {name: pick_apple, subtask: pick, target: 013_apple}
  - {name: place_apple, subtask: place, target: 013_apple}
  - {name: open_fridge, subtask: open, target: fridge}
  # Not one of the paper's seven; MS-HAB has its RL expert and gen_data.py accepts these labels.
  - name: close_fridge
    subtask: close
    target: fridge
    episode_filter: {type: mshab_label, accept: [closed_success, success_then_excessive_collisions]}
  - {name: pick_bowl, subtask: pick, target: 024_bowl}
  - {name: place_bowl, subtask: place, target: 024_bowl}
  # MS-HAB's "kitchen_counter" articulation is the drawer.
  - {name: open_drawer, subtask: open, target: kitchen_counter}
  - {name: close_drawer, subtask: close, target: kitchen_counter}
