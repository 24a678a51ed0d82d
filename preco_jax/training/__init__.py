"""Training a PreCo model: the train loop with resumable verified orbax checkpoints, and the
evaluation of a trained model against persistence and marginal baselines."""
