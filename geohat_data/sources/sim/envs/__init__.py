"""Built-in offline ManiSkill scenes with the MS-HAB subtask interface."""
