"""The CoMic agent (paper sections 3 and 5): high levels, low-level policies, V-MPO learner.

- `spec`: what the agent knows of its tasks (`AgentSpec`: observation groups and roles, reward
  terms) and the observation statistics.
- `networks`: a high level per task (the reference encoder for tracking), the shared low level
  `mlp` / `lstm` / `mixture` / `product`, per-term values; `make_networks`, `param_counts`.
- `distributions`: Gaussian, mixture (eq. 2) and product-of-Gaussians (eq. 3) as pure functions.
- `losses`: pure losses (lambda-returns, value, V-MPO via `rlax.vmpo_loss`, beta-KL of eq. 1).
- `vmpo`: `VMPOConfig`, `Trajectory`, `TrainState` and `agent_loss`; `learner`: optimisers
  (freezing a loaded low level) and the jitted `make_update`.
- `actor`: the policy in batched tasks; `evaluation`: the mean policy's figures.
- `config`: `TrainConfig`, saved as a run's config.json; `checkpoints`: the run directory.
- `train`: the loop; `commands`: `comic train` / `comic eval`.
"""
