"""Learning: the policy model, its sequence loader, the trainer, the learned
policy that acts from a checkpoint, and the pipeline from a task and a
preset to a trained checkpoint."""
