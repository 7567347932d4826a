"""The simulation wing, shared by `collect` and `evaluate`: task definitions, the run layout and
worker pool (runtime), built-in scenes, experts, the MS-HAB path, the rollout collector, policy
evaluation and the policy-input converter."""
